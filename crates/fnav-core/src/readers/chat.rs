//! Per-step chat training files (JanusVLN / FutureNav): a JSON list or JSON Lines of
//! `{id: "<episode>/<frame file>", images: [...], conversations: [{from: human, value},
//! {from: gpt, value: ACTION}]}`, regrouped into episodes. Steps are ordered by the number in
//! the frame file name (`step_0012_MOVE_FORWARD.png` or `005.jpg`), and must be consecutive,
//! so previous/next links survive whatever the naming.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use serde_json::Value;

use super::common::{self, Record};
use super::{check_episode, Collector};
use crate::episode::{action_from_name, ChatStep, Episode, FrameFile, Trajectory};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::readers::source::SourceSpec;

/// One parsed record before regrouping.
struct StepRecord {
    location: Location,
    id: String,
    number: u64,
    images: Vec<String>,
    prompt: String,
    action: u8,
}

pub fn read(spec: &SourceSpec, collector: &mut Collector) -> Result<()> {
    let path = spec.path.as_path();
    let images_root: Arc<Path> = match spec.option("images") {
        Some(dir) => Path::new(dir).into(),
        None => path.parent().unwrap_or(Path::new(".")).into(),
    };
    // Group by episode in order of first appearance; a bad record spoils its whole episode.
    // Records are streamed, each parsed and dropped before the next: only the kept fields stay.
    let mut order: Vec<String> = Vec::new();
    let mut groups: HashMap<String, Result<Vec<StepRecord>>> = HashMap::new();
    // `id`: the record's own, when it has one, even where the rest of it cannot be read.
    let mut add = |location: Location, parsed: Result<StepRecord>, id: Option<&str>| -> Result<()> {
        let episode = match parsed.as_ref().map(|step| step.id.as_str()).ok().or(id) {
            Some(id) => episode_of(id).to_string(),
            // No id at all (so `parsed` is an error): the record alone is skipped.
            None => return parsed.map(|_| ()).or_else(|e| collector.skip(location.record.as_deref(), e)),
        };
        let group = groups.entry(episode.clone()).or_insert_with(|| {
            order.push(episode.clone());
            Ok(Vec::new())
        });
        match (group.as_mut(), parsed) {
            (Ok(steps), Ok(step)) => steps.push(step),
            (Ok(_), Err(e)) => *group = Err(e),
            (Err(_), _) => {}
        }
        Ok(())
    };
    let step_of = |location: Location, value: &Value| Record::new(value, location).and_then(|r| step_record(&r));
    if is_json_lines(path) {
        common::stream_json_lines(path, |line, value| {
            let location = Location::file(path).record(format!("line {line}"));
            add(location.clone(), step_of(location, &value), value.get("id").and_then(Value::as_str))
        })?;
    } else {
        common::stream_json_list(path, None, |i, raw| {
            let location = Location::file(path).record(format!("[{i}]"));
            match common::parse_record(raw, location.clone()) {
                Ok(value) => add(location.clone(), step_of(location, &value), value.get("id").and_then(Value::as_str)),
                Err(e) => add(location, Err(e), common::raw_string_member(raw, "id").as_deref()),
            }
        })?;
    }
    for episode in order {
        let Some(steps) = groups.remove(&episode) else { continue }; // `order` lists each group once
        let made = steps.and_then(|steps| regroup(&episode, steps, &images_root));
        collector.add(&episode, made)?;
    }
    Ok(())
}

fn is_json_lines(path: &Path) -> bool {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    name.ends_with(".jsonl") || name.ends_with(".jsonl.gz")
}

/// `7/step_0012_MOVE_FORWARD.png` → `7`; an id without `/` is its own episode.
fn episode_of(id: &str) -> &str {
    id.rsplit_once('/').map_or(id, |(episode, _)| episode)
}

fn step_record(record: &Record) -> Result<StepRecord> {
    let id = record.str("id")?.to_string();
    let frame_file = id.rsplit_once('/').map_or(id.as_str(), |(_, f)| f);
    let number = common::frame_number(frame_file).ok_or_else(|| {
        record.error(
            InputProblem::InconsistentRecords,
            "id",
            format!("`{id}` does not end in a numbered frame file (step_NNNN_ACTION.ext or NNN.jpg), so its step is unknown"),
        )
    })?;
    let images: Vec<String> = record
        .array("images")?
        .iter()
        .enumerate()
        .map(|(k, v)| {
            v.as_str()
                .map(str::to_string)
                .ok_or_else(|| record.error(InputProblem::WrongType, &format!("images[{k}]"), "expected a path string"))
        })
        .collect::<Result<_>>()?;
    if images.is_empty() {
        return Err(record.error(InputProblem::MissingFrame, "images", "the record has no images"));
    }
    let turns = record.array("conversations")?;
    let turn = |who: &str| -> Result<String> {
        turns
            .iter()
            .find(|t| t.get("from").and_then(Value::as_str) == Some(who))
            .and_then(|t| t.get("value").and_then(Value::as_str))
            .map(str::to_string)
            .ok_or_else(|| {
                record.error(
                    InputProblem::MissingField,
                    "conversations",
                    format!("no `{who}` turn with a string value"),
                )
            })
    };
    let prompt = turn("human")?;
    let answer = turn("gpt")?;
    let action = action_from_name(answer.trim()).ok_or_else(|| {
        record.error(
            InputProblem::BadAction,
            "conversations.gpt",
            format!("`{answer}` is not one of STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT"),
        )
    })?;
    Ok(StepRecord { location: record.location.clone(), id, number, images, prompt, action })
}

fn regroup(episode: &str, mut steps: Vec<StepRecord>, images_root: &Arc<Path>) -> Result<(Trajectory, Vec<Episode>)> {
    steps.sort_by_key(|s| s.number);
    for pair in steps.windows(2) {
        if pair[1].number != pair[0].number + 1 {
            let problem = if pair[1].number == pair[0].number { "appears twice" } else { "is followed by a gap" };
            return Err(FnavError::input(
                InputProblem::InconsistentRecords,
                pair[1].location.clone().field("id"),
                format!(
                    "episode `{episode}`: step {} {problem} (next is {}); steps must be consecutive to keep next-frame links",
                    pair[0].number, pair[1].number
                ),
            ));
        }
    }
    let mut frames = Vec::with_capacity(steps.len());
    let mut index_of: HashMap<&str, u32> = HashMap::new();
    for (k, step) in steps.iter().enumerate() {
        let Some(current) = step.images.last() else {
            return Err(FnavError::input(
                InputProblem::MissingFrame,
                step.location.clone().field("images"),
                "the record has no images",
            ));
        };
        // Refuses paths that climb out of the images root; the path itself is rebuilt on use.
        common::resolve_under(images_root, current, || step.location.clone().field("images"))?;
        if index_of.insert(current.as_str(), k as u32).is_some() {
            return Err(FnavError::input(
                InputProblem::InconsistentRecords,
                step.location.clone().field("images"),
                format!("current frame `{current}` is also the current frame of an earlier step"),
            ));
        }
        frames.push(FrameFile::on_disk(current.clone()));
    }
    let mut chat = Vec::with_capacity(steps.len());
    for (k, step) in steps.iter().enumerate() {
        let mut history = Vec::with_capacity(step.images.len());
        for (j, image) in step.images.iter().enumerate() {
            common::resolve_under(images_root, image, || step.location.clone().field(format!("images[{j}]")))?;
            match index_of.get(image.as_str()) {
                Some(&i) if i as usize <= k => history.push(i),
                _ => {
                    return Err(FnavError::input(
                        InputProblem::InconsistentRecords,
                        step.location.clone().field(format!("images[{j}]")),
                        format!("`{image}` is not the current frame of this or an earlier step of episode `{episode}`"),
                    ))
                }
            }
        }
        chat.push(ChatStep { prompt: step.prompt.clone(), history, images: step.images.clone(), id: step.id.clone() });
    }
    let actions: Vec<u8> = steps.iter().map(|s| s.action).collect();
    let instruction = instruction_from_prompt(&steps[0].prompt);
    check_episode(&instruction, &actions, frames.len(), &steps[0].location, "conversations.gpt")?;
    let episode = Episode {
        id: episode.to_string(),
        trajectory: 0,
        instruction,
        actions,
        taken: None,
        scene_id: None,
        trajectory_id: None,
        extra: Default::default(),
        chat: Some(chat),
    };
    Ok((Trajectory { root: images_root.clone(), frames }, vec![episode]))
}

/// The instruction inside the released prompt ("... Your task is to {instruction} \n You
/// should ..."): exactly what the template's `{instruction}` held, newlines and outer spaces
/// included, so that the template gives back the stored prompt (the released trainer feeds the
/// stored prompt verbatim). A prompt without the template's tail: the first line after the lead,
/// trimmed; without the lead: the prompt without its `<image>` placeholders.
pub fn instruction_from_prompt(prompt: &str) -> String {
    const LEAD: &str = "Your task is to ";
    const TAIL: &str = " \n You should";
    if let Some(start) = prompt.find(LEAD) {
        let rest = &prompt[start + LEAD.len()..];
        if let Some(end) = rest.find(TAIL) {
            return rest[..end].to_string();
        }
        let end = rest.find('\n').unwrap_or(rest.len());
        return rest[..end].trim().to_string();
    }
    prompt.replace("<image>", "").trim().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instruction_is_found_inside_the_released_prompt() {
        let prompt = "<image>\n<image>\nThese images are your historical observations and your current observation.\n Your task is to walk past the sofa and stop. \n You should take one of the following actions:\n MOVE_FORWARD";
        assert_eq!(instruction_from_prompt(prompt), "walk past the sofa and stop.");
        assert_eq!(instruction_from_prompt("<image>\nGo left."), "Go left.");
    }

    #[test]
    fn instruction_keeps_its_newlines_and_outer_spaces() {
        let prompt = "<image>\nThese images are your historical observations and your current observation.\n Your task is to  walk past the sofa.\nThen stop.  \n You should take one of the following actions:\n STOP.";
        assert_eq!(instruction_from_prompt(prompt), " walk past the sofa.\nThen stop. ");
    }

    #[test]
    fn episodes_come_from_the_id_prefix() {
        assert_eq!(episode_of("7/step_0012_MOVE_FORWARD.png"), "7");
        assert_eq!(episode_of("scene/123/005.jpg"), "scene/123");
    }
}
