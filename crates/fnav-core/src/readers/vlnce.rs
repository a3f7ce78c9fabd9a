//! VLN-CE episode files (R2R-CE `{split}.json.gz`, RxR-CE `{split}_guide.json.gz`), their
//! ground truth (`{split}_gt.json.gz`) and rendered frames, in the per-episode steps layout
//! (`{frames}/{episode_id}/step_NNNN_ACTION.png`) or the StreamVLN layout
//! (`{frames}/{episode_id}/rgb/NNN.jpg`).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde_json::Value;

use super::common::{self, Record};
use super::{check_episode, Collector};
use crate::episode::{Episode, Extra, FrameFile, Trajectory};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::readers::source::SourceSpec;

/// RxR's default language filter, as the VLN-CE RxR task uses it.
pub const DEFAULT_LANGUAGES: &str = "en-US+en-IN";

/// Extra episode fields kept verbatim for users.
const KEPT_FIELDS: [&str; 5] = ["start_position", "start_rotation", "goals", "reference_path", "info"];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    Steps,
    StreamVln,
    Auto,
}

pub fn read(spec: &SourceSpec, collector: &mut Collector) -> Result<()> {
    let episodes_path = spec.path.as_path();
    let frames_root: Arc<Path> = Path::new(spec.option("frames").ok_or_else(|| {
        FnavError::input(
            InputProblem::BadSourceSpec,
            Location::file(&spec.path).field("frames"),
            format!(
                "source `{}`: vlnce sources need frames=DIR (the rendered frames; episode files hold none)",
                spec.name
            ),
        )
    })?)
    .into();
    let layout = match spec.option("layout").unwrap_or("auto") {
        "steps" => Layout::Steps,
        "streamvln" => Layout::StreamVln,
        "auto" => Layout::Auto,
        other => {
            return Err(FnavError::input(
                InputProblem::BadSourceSpec,
                Location::file(&spec.path).field("layout"),
                format!("source `{}`: layout= takes steps, streamvln or auto, not `{other}`", spec.name),
            ))
        }
    };
    let languages: Vec<&str> =
        spec.option("languages").unwrap_or(DEFAULT_LANGUAGES).split('+').filter(|l| !l.is_empty()).collect();

    let gt = read_ground_truth(spec, episodes_path)?;

    // One episode at a time, streamed: the file is never held whole (`instruction_vocab` is
    // skipped unread).
    common::stream_json_list(episodes_path, Some("episodes"), |i, raw| {
        let location = Location::file(episodes_path).record(format!("episodes[{i}]"));
        let value = match common::parse_record(raw, location.clone()) {
            Ok(value) => value,
            Err(e) => return collector.skip(Some(&format!("episodes[{i}]")), e),
        };
        let value = &value;
        let record = match Record::new(value, location) {
            Ok(r) => r,
            Err(e) => return collector.skip(Some(&format!("episodes[{i}]")), e),
        };
        let id = match record.id("episode_id") {
            Ok(id) => id,
            Err(e) => return collector.skip(Some(&format!("episodes[{i}]")), e),
        };
        if let Some(language) = language_of(&record) {
            if !languages.iter().any(|l| *l == language) {
                collector.filter(1);
                return Ok(());
            }
        }
        let record = Record { object: record.object, location: Location::file(episodes_path).record(&id) };
        let made = episode(&record, raw.get(), &id, gt.as_ref(), &frames_root, layout);
        collector.add(&id, made)
    })?;
    Ok(())
}

fn language_of(record: &Record) -> Option<String> {
    record.get("instruction")?.get("language")?.as_str().map(str::to_string)
}

/// One ground-truth entry; `locations` and `forward_steps` are skipped unread.
#[derive(serde::Deserialize)]
struct GtEntry {
    actions: Vec<Value>,
}

struct GroundTruth {
    path: PathBuf,
    entries: HashMap<String, GtEntry>,
}

/// `gt=auto` (the default) takes `{name}_gt.json.gz` beside the episodes when it exists.
fn read_ground_truth(spec: &SourceSpec, episodes_path: &Path) -> Result<Option<GroundTruth>> {
    let path = match spec.option("gt").unwrap_or("auto") {
        "none" => return Ok(None),
        "auto" => {
            let name = episodes_path.file_name().unwrap_or_default().to_string_lossy();
            let stem = name.strip_suffix(".json.gz").unwrap_or(&name);
            let candidate = episodes_path.with_file_name(format!("{stem}_gt.json.gz"));
            if !candidate.exists() {
                return Ok(None);
            }
            candidate
        }
        explicit => PathBuf::from(explicit),
    };
    let entries = common::read_json_as(&path)?;
    Ok(Some(GroundTruth { path, entries }))
}

fn episode(
    record: &Record,
    raw: &str,
    id: &str,
    gt: Option<&GroundTruth>,
    frames_root: &Arc<Path>,
    layout: Layout,
) -> Result<(Trajectory, Vec<Episode>)> {
    let instruction = record.object("instruction")?;
    let text = instruction.str("instruction_text")?.to_string();
    let gt_actions = match gt {
        Some(gt) => Some(gt_actions(gt, id)?),
        None => None,
    };

    let episode_dir = common::resolve_under(frames_root, id, || record.at("episode_id"))?;
    if !episode_dir.is_dir() {
        return Err(FnavError::input(
            InputProblem::MissingFrame,
            record.at("episode_id"),
            format!("no frames for this episode: {} is not a directory", episode_dir.display()),
        ));
    }
    let streamvln = match layout {
        Layout::StreamVln => true,
        Layout::Steps => false,
        Layout::Auto => episode_dir.join("rgb").is_dir(),
    };
    let (frames, actions) = if streamvln {
        let files = common::list_frames(&episode_dir.join("rgb"))?;
        let frames = frame_files(&files, &format!("{id}/rgb"));
        let actions = gt_actions.ok_or_else(|| {
            FnavError::input(
                InputProblem::MissingField,
                record.at("episode_id"),
                "StreamVLN-layout frames carry no actions: give the ground truth (gt=PATH)",
            )
        })?;
        (frames, actions)
    } else {
        let files = common::list_frames(&episode_dir)?;
        let frames = frame_files(&files, id);
        let named = step_name_actions(&files, &episode_dir)?;
        let actions = match (gt_actions, gt) {
            (Some(actions), Some(gt)) => {
                check_names_agree(&named, &actions, &episode_dir, gt)?;
                actions
            }
            _ => named,
        };
        (frames, actions)
    };
    let gt_field = if gt.is_some() { "actions (ground truth)" } else { "frame file names" };
    check_episode(&text, &actions, frames.len(), &record.location, gt_field)?;

    let fields: BTreeMap<String, Box<serde_json::value::RawValue>> = serde_json::from_str(raw)
        .map_err(|e| FnavError::input(InputProblem::Json, record.location.clone(), format!("cannot be read: {e}")))?;
    let mut extra = Extra::new();
    for key in KEPT_FIELDS {
        if record.get(key).is_some() {
            extra.insert(key.to_string(), fields[key].clone());
        }
    }
    if let Some(language) = language_of(record) {
        extra.insert("language".into(), common::raw(&Value::String(language)));
    }
    let episode = Episode {
        id: id.to_string(),
        trajectory: 0,
        instruction: text,
        actions,
        taken: None,
        scene_id: record.get("scene_id").and_then(Value::as_str).map(str::to_string),
        trajectory_id: record.get("trajectory_id").map(|v| match v {
            Value::String(s) => s.clone(),
            other => other.to_string(),
        }),
        extra,
        chat: None,
    };
    Ok((Trajectory { root: frames_root.clone(), frames }, vec![episode]))
}

fn gt_actions(gt: &GroundTruth, id: &str) -> Result<Vec<u8>> {
    let location = Location::file(&gt.path).record(id);
    let entry = gt.entries.get(id).ok_or_else(|| {
        FnavError::input(InputProblem::MissingField, location.clone(), "no ground truth for this episode")
    })?;
    entry
        .actions
        .iter()
        .enumerate()
        .map(|(k, a)| {
            let at = || location.clone().field(format!("actions[{k}]"));
            let a = a.as_i64().ok_or_else(|| {
                FnavError::input(
                    InputProblem::WrongType,
                    at(),
                    format!("expected an integer action, found {}", common::type_name(a)),
                )
            })?;
            common::check_action(a, at)
        })
        .collect()
}

fn frame_files(files: &[(String, PathBuf)], prefix: &str) -> Vec<FrameFile> {
    files.iter().map(|(name, _)| FrameFile::on_disk(format!("{prefix}/{name}"))).collect()
}

/// Actions from `step_NNNN_ACTION.ext` names; every frame must carry one.
fn step_name_actions(files: &[(String, PathBuf)], dir: &Path) -> Result<Vec<u8>> {
    files
        .iter()
        .map(|(name, path)| {
            common::action_in_step_name(name).ok_or_else(|| {
                FnavError::input(
                    InputProblem::BadAction,
                    Location::file(path).field("file name"),
                    format!(
                        "`{name}` in {} is not step_NNNN_ACTION.ext with ACTION one of STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT",
                        dir.display()
                    ),
                )
            })
        })
        .collect()
}

fn check_names_agree(named: &[u8], gt: &[u8], dir: &Path, truth: &GroundTruth) -> Result<()> {
    if named.len() != gt.len() {
        return Err(FnavError::input(
            InputProblem::FrameCountMismatch,
            Location::file(dir).field("frames"),
            format!("{} frame files but {} ground-truth actions in {}", named.len(), gt.len(), truth.path.display()),
        ));
    }
    if let Some(k) = named.iter().zip(gt).position(|(a, b)| a != b) {
        return Err(FnavError::input(
            InputProblem::InconsistentRecords,
            Location::file(dir).field(format!("frame {k}")),
            format!(
                "the frame name says {} but the ground truth says {}",
                crate::episode::action_name(named[k]),
                crate::episode::action_name(gt[k])
            ),
        ));
    }
    Ok(())
}
