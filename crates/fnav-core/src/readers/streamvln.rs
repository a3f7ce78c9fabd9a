//! StreamVLN trajectory data: `{dataset}/annotations.json`, a list of
//! `{id, video: "images/<name>", instructions: [..], actions: [-1, a1..aT]}`, with frames in
//! `{dataset}/{video}/rgb/NNN.jpg`. `actions[k]` is the action taken after frame k−1, so
//! `len(actions)` equals the number of frames and the STOP after the last frame is implied.
//! Each instruction is its own episode; the frames are stored once.
//!
//! An entry may also carry `taken_actions` (ours, written by `fnav-train dagger`), in the same
//! convention: where a policy drove and an expert labelled (DAgger), `actions` are the labels and
//! `taken_actions` what the agent did, which previous-action labels and next-frame links follow.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde_json::Value;

use super::common::{self, Record};
use super::{check_episode, Collector};
use crate::episode::{Episode, Extra, FrameFile, Trajectory};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::readers::source::SourceSpec;

pub fn read(spec: &SourceSpec, collector: &mut Collector) -> Result<()> {
    let (root, annotations_path) = locate(&spec.path);
    let root: Arc<Path> = root.into();
    // Streamed, one entry at a time: ScaleVLN's and DAgger's files run to hundreds of MB.
    common::stream_json_list(&annotations_path, None, |i, raw| {
        let label = format!("annotations[{i}]");
        let location = Location::file(&annotations_path).record(&label);
        let made = common::parse_record(raw, location.clone())
            .and_then(|value| Record::new(&value, location).and_then(|r| entry(&r, &root, collector)));
        collector.add(&label, made)
    })?;
    Ok(())
}

/// Accepts the dataset folder or the annotations file itself.
fn locate(path: &Path) -> (PathBuf, PathBuf) {
    if path.is_dir() {
        (path.to_path_buf(), path.join("annotations.json"))
    } else {
        (path.parent().unwrap_or(Path::new(".")).to_path_buf(), path.to_path_buf())
    }
}

fn entry(record: &Record, root: &Arc<Path>, collector: &mut Collector) -> Result<(Trajectory, Vec<Episode>)> {
    let id = record.id("id")?;
    let record = Record { object: record.object, location: record.location.clone().record(format!("id {id}")) };
    let video = record.str("video")?;
    let video_dir = common::resolve_under(root, video, || record.at("video"))?;
    let rgb = video_dir.join("rgb");
    if !rgb.is_dir() {
        return Err(FnavError::input(
            InputProblem::MissingFrame,
            record.at("video"),
            format!("no frames: {} is not a directory", rgb.display()),
        ));
    }
    let files = common::list_frames(&rgb)?;
    let frames: Vec<FrameFile> =
        files.iter().map(|(name, _)| FrameFile::on_disk(format!("{video}/rgb/{name}"))).collect();

    let raw = record.actions("actions")?;
    if raw.len() != frames.len() {
        return Err(record.error(
            InputProblem::FrameCountMismatch,
            "actions",
            format!("{} actions but {} frames in {} (expected equal)", raw.len(), frames.len(), rgb.display()),
        ));
    }
    let actions = common::dummy_first_actions(&raw, "StreamVLN", |field| record.at(field))?;
    let taken = match record.get("taken_actions") {
        None | Some(Value::Null) => None,
        Some(_) => {
            let raw_taken = record.actions("taken_actions")?;
            if raw_taken.len() != raw.len() {
                return Err(record.error(
                    InputProblem::FrameCountMismatch,
                    "taken_actions",
                    format!(
                        "{} taken actions but {} actions (expected one per frame, as actions)",
                        raw_taken.len(),
                        raw.len()
                    ),
                ));
            }
            let at = |field: &str| record.at(&field.replace("actions", "taken_actions"));
            Some(common::dummy_first_actions(&raw_taken, "StreamVLN", at)?)
        }
    };

    let instructions = record.array("instructions")?;
    let mut episodes = Vec::new();
    for (k, text) in instructions.iter().enumerate() {
        let field = format!("instructions[{k}]");
        let episode_id = format!("{id}_{k}");
        let made = match text.as_str() {
            Some(text) => check_episode(
                text,
                &actions,
                frames.len(),
                &record.location.clone().record(format!("id {id}, {field}")),
                "actions",
            )
            .map(|_| text.to_string()),
            None => Err(record.error(InputProblem::WrongType, &field, "expected a string instruction")),
        };
        match made {
            Ok(text) => episodes.push(Episode {
                id: episode_id,
                trajectory: 0,
                instruction: text,
                actions: actions.clone(),
                taken: taken.clone(),
                scene_id: None,
                trajectory_id: Some(id.clone()),
                extra: Extra::from([
                    ("video".to_string(), common::raw(&Value::String(video.to_string()))),
                    ("instruction_index".to_string(), common::raw(&Value::from(k))),
                ]),
                chat: None,
            }),
            Err(e) => collector.skip(Some(&episode_id), e)?,
        }
    }
    if instructions.is_empty() {
        return Err(record.error(InputProblem::EmptyInstruction, "instructions", "no instructions"));
    }
    Ok((Trajectory { root: root.clone(), frames }, episodes))
}
