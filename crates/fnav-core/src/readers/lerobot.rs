//! InternData-N1 VLN-CE in the LeRobot v2.1 layout. Each scene is a LeRobot root:
//! `meta/info.json` (`codebase_version` "v2.1", `chunks_size`, `data_path`),
//! `meta/episodes.jsonl` (`{episode_index, tasks: [str], length}`, the instructions joined with
//! `<INSTRUCTION_SEP>` in `tasks[0]`), `data/chunk-NNN/episode_NNNNNN.parquet` (the `action`
//! column: −1 a dummy first step, 1 forward, 2 left, 3 right, 5 look down; STOP not stored), and
//! the frames as JPEG files, per camera setting S,
//! `videos/chunk-NNN/observation.images.rgb.S/episode_NNNNNN_{frame}.jpg`.
//!
//! One trajectory per episode (the chosen camera's frames, stored once), one episode per
//! instruction over it. The rule for actions outside FutureNav's four: an episode with a look-down
//! step (5) is left out and counted as filtered (the manifest's `filtered`), because the agent
//! cannot look down and a look-down changes the view of every later frame; any other id is a
//! `bad_action`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::Field;
use serde_json::Value;

use super::common::{self, Record};
use super::{check_episode, Collector};
use crate::episode::{Episode, Extra, FrameFile, Trajectory};
use crate::error::{FnavError, InputProblem, IoContext, Location, Result};
use crate::readers::source::SourceSpec;

/// VLN-CE's agent camera: 1.25 m high, level.
pub const DEFAULT_CAMERA: &str = "125cm_0deg";
pub const INSTRUCTION_SEP: &str = "<INSTRUCTION_SEP>";
const LOOK_DOWN: i64 = 5;
const INFO: &str = "meta/info.json";

pub fn read(spec: &SourceSpec, collector: &mut Collector) -> Result<()> {
    let camera = spec.option("camera").unwrap_or(DEFAULT_CAMERA);
    let (base, scenes) = scene_roots(&spec.path)?;
    let base: Arc<Path> = base.into();
    for scene in scenes {
        read_scene(&base, &scene, camera, collector)?;
    }
    Ok(())
}

/// The folder frame names are relative to, and the scene roots under `path` in name order:
/// `path` itself when it holds `meta/info.json`, else each sub-folder that does.
fn scene_roots(path: &Path) -> Result<(PathBuf, Vec<PathBuf>)> {
    if path.join(INFO).is_file() {
        let parent = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        return Ok((parent, vec![path.to_path_buf()]));
    }
    if !path.is_dir() {
        return Err(FnavError::input(
            InputProblem::MissingFile,
            Location::file(path),
            "not a folder: give a LeRobot root (with meta/info.json) or a folder of them (one per scene)",
        ));
    }
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(path)
        .at(path)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(INFO).is_file())
        .collect();
    scenes.sort();
    if scenes.is_empty() {
        return Err(FnavError::input(
            InputProblem::MissingFile,
            Location::file(path.join(INFO)),
            "no LeRobot root here: neither the folder nor any sub-folder holds meta/info.json",
        ));
    }
    Ok((path.to_path_buf(), scenes))
}

struct Layout {
    chunks_size: u64,
    data_path: String,
}

fn read_layout(root: &Path) -> Result<Layout> {
    let path = root.join(INFO);
    let value = common::read_json(&path)?;
    let record = Record::new(&value, Location::file(&path))?;
    let version = record.str("codebase_version")?;
    if version != "v2.1" {
        return Err(record.error(
            InputProblem::BadSourceSpec,
            "codebase_version",
            format!(
                "LeRobot {version}: this reader takes the v2.1 layout (one parquet file per episode, frames as JPEG \
                 files), as InternData-N1 ships it"
            ),
        ));
    }
    let chunks_size = match record.get("chunks_size") {
        Some(v) => v
            .as_u64()
            .filter(|&n| n > 0)
            .ok_or_else(|| record.error(InputProblem::WrongType, "chunks_size", "expected a positive integer"))?,
        None => 1000,
    };
    let data_path = match record.get("data_path") {
        Some(_) => record.str("data_path")?.to_string(),
        None => "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".to_string(),
    };
    Ok(Layout { chunks_size, data_path })
}

/// The widest `{name:0Nd}` field a template may ask for (a u64 has at most 20 digits).
const MAX_TEMPLATE_WIDTH: usize = 32;

/// Fills LeRobot's `{name}` / `{name:0Nd}` path template; a field's width is bounded.
fn fill(template: &str, values: &[(&str, u64)]) -> std::result::Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else { break };
        let inside = &rest[open + 1..open + close];
        let (name, format) = inside.split_once(':').unwrap_or((inside, ""));
        match values.iter().find(|(n, _)| *n == name) {
            Some((_, v)) => {
                let digits = format.trim_start_matches('0').trim_end_matches('d');
                let width: usize = if digits.is_empty() {
                    0
                } else {
                    digits.parse().ok().filter(|w| *w <= MAX_TEMPLATE_WIDTH).ok_or_else(|| {
                        format!("`{{{inside}}}` asks for a width of `{digits}` digits (at most {MAX_TEMPLATE_WIDTH})")
                    })?
                };
                out.push_str(&format!("{v:0width$}"));
            }
            None => out.push_str(&rest[open..=open + close]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

fn read_scene(base: &Arc<Path>, root: &Path, camera: &str, collector: &mut Collector) -> Result<()> {
    let layout = read_layout(root)?;
    let scene = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let episodes_path = root.join("meta/episodes.jsonl");
    common::stream_json_lines(&episodes_path, |line, value| {
        let location = Location::file(&episodes_path).record(format!("line {line}"));
        let record = Record::new(&value, location)?;
        let index = record
            .get("episode_index")
            .and_then(Value::as_u64)
            .ok_or_else(|| record.error(InputProblem::WrongType, "episode_index", "expected a non-negative integer"))?;
        let label = format!("{scene}/{index}");
        let made = episode(&record, root, base, &scene, index, camera, &layout);
        match made {
            Ok(Some(made)) => collector.add(&label, Ok(made)),
            Ok(None) => {
                collector.filter(instructions(&record).map_or(1, |i| i.len()));
                Ok(())
            }
            Err(e) => collector.add(&label, Err(e)),
        }
    })
}

fn instructions(record: &Record) -> Result<Vec<String>> {
    let tasks = record.array("tasks")?;
    let first = tasks.first().and_then(Value::as_str).ok_or_else(|| {
        record.error(InputProblem::EmptyInstruction, "tasks[0]", "expected the instructions as a string")
    })?;
    Ok(first.split(INSTRUCTION_SEP).map(|s| s.trim().to_string()).collect())
}

/// The trajectory and its episodes, or None when the episode is left out by the look-down rule.
fn episode(
    record: &Record,
    root: &Path,
    base: &Arc<Path>,
    scene: &str,
    index: u64,
    camera: &str,
    layout: &Layout,
) -> Result<Option<(Trajectory, Vec<Episode>)>> {
    let chunk = index / layout.chunks_size;
    let info = || Location::file(root.join(INFO)).field("data_path");
    let relative = fill(&layout.data_path, &[("episode_chunk", chunk), ("episode_index", index)])
        .map_err(|e| FnavError::input(InputProblem::BadSourceSpec, info(), e))?;
    let data = common::resolve_under(root, &relative, info)?;
    let length = match record.get("length") {
        None => None,
        Some(value) => Some(value.as_u64().ok_or_else(|| {
            record.error(InputProblem::WrongType, "length", format!("expected a non-negative integer, got {value}"))
        })?),
    };
    let raw = read_actions(&data)?;
    let at = |field: &str| Location::file(&data).record(format!("episode {index}")).field(field.to_string());
    if let Some(length) = length {
        if length != raw.len() as u64 {
            return Err(FnavError::input(
                InputProblem::FrameCountMismatch,
                at("action"),
                format!("{} rows, but meta/episodes.jsonl says length {length}", raw.len()),
            ));
        }
    }
    if raw.contains(&LOOK_DOWN) {
        return Ok(None);
    }
    let actions = common::dummy_first_actions(&raw, "LeRobot", |field| at(&field.replace("actions", "action")))?;

    let videos = root.join(format!("videos/chunk-{chunk:03}"));
    let dir = videos.join(format!("observation.images.rgb.{camera}"));
    if !dir.is_dir() {
        let mut present: Vec<String> = std::fs::read_dir(&videos)
            .map(|r| {
                r.filter_map(|e| e.ok())
                    .filter_map(|e| {
                        e.file_name().to_string_lossy().strip_prefix("observation.images.rgb.").map(str::to_string)
                    })
                    .collect()
            })
            .unwrap_or_default();
        present.sort();
        return Err(FnavError::input(
            InputProblem::MissingFrame,
            Location::file(&dir).record(format!("episode {index}")),
            format!("no frames for camera `{camera}` (camera= takes one of: {})", present.join(", ")),
        ));
    }
    let prefix = format!("episode_{index:06}_");
    let frames_at = || Location::file(&dir).record(format!("episode {index}"));
    let mut files: Vec<(u64, String)> = Vec::new();
    for entry in std::fs::read_dir(&dir).at(&dir)? {
        let entry = entry.at(&dir)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let number = name.strip_prefix(&prefix).and_then(|rest| rest.strip_suffix(".jpg")).and_then(|n| n.parse().ok());
        if let Some(number) = number {
            common::check_regular_file_under(root, &entry.path(), frames_at)?;
            files.push((number, name));
        }
    }
    files.sort();
    // Exactly frames 0..n-1, once each: a renamed, missing or doubled frame would shift every later one.
    for (expected, (number, name)) in files.iter().enumerate() {
        if *number != expected as u64 {
            let detail = if files[..expected].iter().any(|(n, _)| n == number) {
                format!("{name} is frame {number} again (another file has that number)")
            } else {
                format!("no frame {expected}: the next is {name}")
            };
            return Err(FnavError::input(
                InputProblem::MissingFrame,
                frames_at(),
                format!("frames {prefix}N.jpg must be numbered 0..{} once each; {detail}", files.len().max(1) - 1),
            ));
        }
    }
    let relative = root
        .strip_prefix(base)
        .unwrap_or(root)
        .join(format!("videos/chunk-{chunk:03}/observation.images.rgb.{camera}"));
    let frames: Vec<FrameFile> =
        files.iter().map(|(_, name)| FrameFile::on_disk(relative.join(name).to_string_lossy().into_owned())).collect();
    if frames.len() != raw.len() {
        return Err(FnavError::input(
            InputProblem::FrameCountMismatch,
            Location::file(&dir).record(format!("episode {index}")),
            format!("{} frames {prefix}*.jpg but {} actions in {}", frames.len(), raw.len(), data.display()),
        ));
    }
    let texts = instructions(record)?;
    let mut episodes = Vec::with_capacity(texts.len());
    for (k, text) in texts.iter().enumerate() {
        check_episode(
            text,
            &actions,
            frames.len(),
            &record.location.clone().record(format!("episode {index}, instruction {k}")),
            "action",
        )?;
        episodes.push(Episode {
            id: format!("{scene}/{index}_{k}"),
            trajectory: 0,
            instruction: text.clone(),
            actions: actions.clone(),
            taken: None,
            scene_id: Some(scene.to_string()),
            trajectory_id: Some(format!("{scene}/{index}")),
            extra: Extra::from([
                ("camera".to_string(), common::raw(&Value::from(camera))),
                ("episode_index".to_string(), common::raw(&Value::from(index))),
                ("instruction_index".to_string(), common::raw(&Value::from(k))),
            ]),
            chat: None,
        });
    }
    Ok(Some((Trajectory { root: base.clone(), frames }, episodes)))
}

/// The `action` column of one episode's parquet file, row by row (a scalar or a one-element list).
fn read_actions(path: &Path) -> Result<Vec<i64>> {
    let bad = |message: String| FnavError::input(InputProblem::BadTable, Location::file(path).field("action"), message);
    common::check_regular_file(path, || Location::file(path))?;
    let file = std::fs::File::open(path).map_err(|e| {
        let problem =
            if e.kind() == std::io::ErrorKind::NotFound { InputProblem::MissingFile } else { InputProblem::BadTable };
        FnavError::input(problem, Location::file(path), format!("cannot open the episode's parquet file: {e}"))
    })?;
    let reader = SerializedFileReader::new(file).map_err(|e| bad(format!("not a readable parquet file: {e}")))?;
    let schema = reader.metadata().file_metadata().schema();
    let Some(column) = schema.get_fields().iter().find(|f| f.name() == "action").cloned() else {
        return Err(FnavError::input(
            InputProblem::BadTable,
            Location::file(path).field("action"),
            "no `action` column",
        ));
    };
    let projection = parquet::schema::types::Type::group_type_builder(schema.name())
        .with_fields(vec![column])
        .build()
        .map_err(|e| bad(e.to_string()))?;
    let rows = reader.get_row_iter(Some(projection)).map_err(|e| bad(e.to_string()))?;
    let mut actions = Vec::new();
    for (i, row) in rows.enumerate() {
        let row = row.map_err(|e| bad(format!("row {i}: {e}")))?;
        let value = row.get_column_iter().next().map(|(_, f)| f.clone());
        let action = match value {
            Some(Field::Int(v)) => Some(v as i64),
            Some(Field::Long(v)) => Some(v),
            Some(Field::ListInternal(list)) if list.len() == 1 => match &list.elements()[0] {
                Field::Int(v) => Some(*v as i64),
                Field::Long(v) => Some(*v),
                _ => None,
            },
            _ => None,
        };
        actions.push(action.ok_or_else(|| bad(format!("row {i}: expected an integer action (int32 [1])")))?);
    }
    Ok(actions)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates_fill_as_lerobot_writes_them() {
        let t = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        assert_eq!(
            fill(t, &[("episode_chunk", 1), ("episode_index", 1042)]).unwrap(),
            "data/chunk-001/episode_001042.parquet"
        );
        assert_eq!(fill("a/{x}/{unknown}", &[("x", 7)]).unwrap(), "a/7/{unknown}");
        let huge = fill("episode_{episode_index:0100000000d}.parquet", &[("episode_index", 3)]).unwrap_err();
        assert!(huge.contains("at most 32"), "{huge}");
        assert!(fill("{x:099999999999999999999999d}", &[("x", 1)]).is_err());
    }
}
