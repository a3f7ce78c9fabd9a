//! ROS 2 recordings (MCAP bags, CDR messages) as navigation episodes, without ROS installed.
//!
//! A source is one `.mcap` file or a folder searched for them (sorted paths). Per file:
//!
//! * the camera is the topic whose schema is `sensor_msgs/msg/CompressedImage` (kept as encoded)
//!   or `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8 or mono8; encoded to JPEG here); the
//!   pose is the `nav_msgs/msg/Odometry`, `geometry_msgs/msg/PoseStamped` or
//!   `PoseWithCovarianceStamped` topic. Each is found by schema, or named with `camera=` /
//!   `pose=` when a file has several;
//! * times are the messages' header stamps (`time=log` for the log times), sorted, so messages
//!   recorded out of order are put back in order (and counted);
//! * one episode per file, or with `segments=TOPIC` (a `std_msgs/msg/String` topic) one per
//!   segment: each marker message starts a segment, at its log time, and its text, when not
//!   empty, is the segment's instruction;
//! * the instruction is, first found: the `instructions=FILE.json` entry for the episode id
//!   (`{"<id>": "<text>"}`), the segment marker's text, the file's `fnav` metadata record's
//!   `instruction` key (`mcap add metadata FILE --name fnav -k instruction=...`);
//! * the pose is discretised into `forward=` metres and `turn=` degrees steps (VLN-CE's 0.25 and
//!   15 by default: `episode::FORWARD_STEP_M`, `TURN_ANGLE_DEG`) ([`discretise`]), each state's
//!   frame is the camera frame nearest in time to it, and the episode records how far the
//!   discrete path strays from the recorded one.
//!
//! Bad recordings are errors naming the file (and the chunk, topic or time): a corrupt chunk
//! (CRC), a missing camera or pose topic, a gap in the pose longer than `max_pose_gap=` seconds
//! (1.0; not split, since each part would follow only part of its instruction), a state with no
//! camera frame within `max_frame_gap=` seconds (0.5; isolated dropped frames are fine), a pose
//! that is not finite or lies more than `max_pose_jump=` metres (2.0) from the one before it (an
//! odometry reset or a glitch would otherwise become thousands of forward steps).
//!
//! Why one module of ~700 lines (with its tests): the reader's options, topic selection, segments
//! and checks are one pass over a bag; CDR decoding and discretisation are modules of their own.

pub mod bag;
pub mod cdr;
pub mod discretise;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rayon::prelude::*;

use self::bag::Scan;
use self::cdr::{Picture, Pose2, IMAGE_SCHEMAS, POSE_SCHEMAS, TEXT_SCHEMA};
use self::discretise::{discretise, StepSizes};
use super::{check_episode, Collector};
use crate::episode::{Episode, Extra, FrameFile, Trajectory, FORWARD_STEP_M, TURN_ANGLE_DEG};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::pixels::frame_check::ImageFormat;
use crate::readers::source::SourceSpec;

/// The metadata record (name, key) that holds a recording's instruction.
const INSTRUCTION_METADATA: (&str, &str) = ("fnav", "instruction");

#[derive(Debug, Clone)]
struct Options {
    camera: Option<String>,
    pose: Option<String>,
    segments: Option<String>,
    instructions: BTreeMap<String, String>,
    log_time: bool,
    sizes: StepSizes,
    max_pose_gap: f64,
    max_pose_jump: f64,
    max_frame_gap: f64,
    jpeg_quality: u8,
}

impl Options {
    fn from_spec(spec: &SourceSpec) -> Result<Options> {
        let bad = |key: &str, message: String| {
            FnavError::input(InputProblem::BadSourceSpec, Location::file(&spec.path).field(key), message)
        };
        let number = |key: &str, default: f64| -> Result<f64> {
            match spec.option(key) {
                None => Ok(default),
                Some(text) => text
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && *v > 0.0)
                    .ok_or_else(|| bad(key, format!("{key}= takes a positive number, not `{text}`"))),
            }
        };
        let instructions = match spec.option("instructions") {
            None => BTreeMap::new(),
            Some(file) => super::common::read_json_as::<BTreeMap<String, String>>(Path::new(file))?,
        };
        let jpeg_quality = number("jpeg_quality", 90.0)?;
        if jpeg_quality > 100.0 || jpeg_quality.fract() != 0.0 {
            return Err(bad("jpeg_quality", format!("jpeg_quality= takes 1..100, not {jpeg_quality}")));
        }
        let log_time = match spec.option("time") {
            None | Some("header") => false,
            Some("log") => true,
            Some(other) => return Err(bad("time", format!("time= takes `header` or `log`, not `{other}`"))),
        };
        Ok(Options {
            camera: spec.option("camera").map(str::to_string),
            pose: spec.option("pose").map(str::to_string),
            segments: spec.option("segments").map(str::to_string),
            instructions,
            log_time,
            sizes: StepSizes {
                forward: number("forward", FORWARD_STEP_M)?,
                turn: number("turn", TURN_ANGLE_DEG)?.to_radians(),
            },
            max_pose_gap: number("max_pose_gap", 1.0)?,
            max_pose_jump: number("max_pose_jump", 2.0)?,
            max_frame_gap: number("max_frame_gap", 0.5)?,
            jpeg_quality: jpeg_quality as u8,
        })
    }
}

pub fn read(spec: &SourceSpec, collector: &mut Collector) -> Result<()> {
    let options = Options::from_spec(spec)?;
    let (root, files) = recordings(&spec.path)?;
    let read: Vec<(String, Result<Vec<Made>>)> = files
        .par_iter()
        .map(|file| {
            let label = recording_id(&root, file);
            let made = read_recording(file, &label, &options);
            (label, made)
        })
        .collect();
    let root: Arc<Path> = root.into();
    for (label, made) in read {
        match made {
            Err(err) => collector.skip(Some(&label), err)?,
            Ok(episodes) => {
                for made in episodes {
                    let pair = made.result.map(|(mut trajectory, episode)| {
                        trajectory.root = root.clone();
                        (trajectory, vec![episode])
                    });
                    collector.add(&made.id, pair)?;
                }
            }
        }
    }
    Ok(())
}

/// One segment's outcome: its episode id and the episode, or why it could not be made.
struct Made {
    id: String,
    result: Result<(Trajectory, Episode)>,
}

/// The `.mcap` files of a source, sorted, and the folder ids are relative to.
fn recordings(path: &Path) -> Result<(PathBuf, Vec<PathBuf>)> {
    if path.is_file() {
        let root = path.parent().unwrap_or(Path::new("")).to_path_buf();
        return Ok((root, vec![path.to_path_buf()]));
    }
    let mut files = Vec::new();
    let mut pending = vec![path.to_path_buf()];
    while let Some(dir) = pending.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|e| FnavError::io(&dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| FnavError::io(&dir, e))?;
            let p = entry.path();
            if p.is_dir() {
                pending.push(p);
            } else if p.extension().is_some_and(|e| e == "mcap") {
                files.push(p);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(FnavError::input(
            InputProblem::MissingTopic,
            Location::file(path),
            "no .mcap recordings in this folder (or below it)",
        ));
    }
    Ok((path.to_path_buf(), files))
}

/// `runs/day1/walk_03` for `ROOT/runs/day1/walk_03.mcap`.
fn recording_id(root: &Path, file: &Path) -> String {
    let relative = file.strip_prefix(root).unwrap_or(file);
    let text = relative.with_extension("").to_string_lossy().replace('\\', "/");
    text.trim_start_matches('/').to_string()
}

/// A time in a report: seconds since the recording's first pose.
struct Clock {
    origin: i64,
}

impl Clock {
    fn at(&self, t: i64) -> String {
        format!("{:.3} s", (t - self.origin) as f64 / 1e9)
    }
}

fn read_recording(file: &Path, id: &str, options: &Options) -> Result<Vec<Made>> {
    let handle = std::fs::File::open(file).map_err(|e| FnavError::io(file, e))?;
    // SAFETY: the map is read-only and lives only in this function; a recording changed by another
    // process while it is read gives wrong bytes (caught by the chunk CRCs), not unsafety here.
    let bytes = unsafe { memmap2::Mmap::map(&handle) }.map_err(|e| FnavError::io(file, e))?;
    let at = |problem: InputProblem, message: String| FnavError::input(problem, Location::file(file), message);
    let scan = Scan::read(
        file,
        &bytes,
        |schema| POSE_SCHEMAS.contains(&schema) || schema == TEXT_SCHEMA,
        |schema| IMAGE_SCHEMAS.contains(&schema),
    )?;

    let camera = choose_topic(&scan, options.camera.as_deref(), &IMAGE_SCHEMAS, "camera", file)?;
    let pose_topic = choose_topic(&scan, options.pose.as_deref(), &POSE_SCHEMAS, "pose", file)?;
    let mut reordered = 0usize;
    let mut poses = timed(&scan, &pose_topic, file, options.log_time, &mut reordered, |schema, data| {
        cdr::stamped_pose(schema, data)
    })?;
    let mut frames: Vec<(i64, u64)> = Vec::new();
    for (channel, messages) in scan.channels_of(&camera) {
        check_cdr(channel, &camera, file)?;
        for m in messages {
            let problem = |e: String| {
                at(
                    InputProblem::BadRecording,
                    format!("camera `{camera}`, message {} (log time {}): {e}", m.ordinal, m.log_time),
                )
            };
            // As for poses: a camera message the scan did not stamp means contradicting channel records.
            let stamp =
                m.stamp.clone().ok_or_else(|| problem("its channel records disagree (a damaged recording)".into()))?;
            let stamp = stamp.map_err(|e| problem(e.to_string()))?;
            frames.push((if options.log_time { m.log_time as i64 } else { stamp }, m.ordinal));
        }
    }
    reordered += out_of_order(&frames);
    frames.sort_by_key(|f| f.0);
    if poses.is_empty() {
        return Err(at(InputProblem::MissingTopic, format!("the pose topic `{pose_topic}` has no messages")));
    }
    if frames.is_empty() {
        return Err(at(InputProblem::MissingTopic, format!("the camera topic `{camera}` has no messages")));
    }
    poses.sort_by_key(|p| p.0);
    for (what, topic, first, last, count) in [
        ("pose", &pose_topic, poses[0].0, poses[poses.len() - 1].0, poses.len()),
        ("camera", &camera, frames[0].0, frames[frames.len() - 1].0, frames.len()),
    ] {
        if count > 1 && first == last && !options.log_time {
            return Err(at(
                InputProblem::TimeGap,
                format!(
                    "all {count} {what} messages on `{topic}` have the header stamp {first} ns: the driver leaves \
                     stamps unset, so every step would show one frame; use time=log (the recording's log times)"
                ),
            ));
        }
    }
    let clock = Clock { origin: poses[0].0 };

    let segments = segments(&scan, options, id, file, &poses)?;
    let metadata_instruction =
        scan.metadata.get(INSTRUCTION_METADATA.0).and_then(|m| m.get(INSTRUCTION_METADATA.1)).cloned();
    let camera_schema = scan.channels_of(&camera)[0].0.schema.clone();

    // Plan every segment, then fetch all their frames in one pass.
    let planned: Vec<(String, Result<Plan>)> = segments
        .into_iter()
        .map(|segment| {
            let instruction = options
                .instructions
                .get(&segment.id)
                .cloned()
                .or(segment.text.filter(|t| !t.trim().is_empty()))
                .or(metadata_instruction.clone())
                .unwrap_or_default();
            let plan = plan_segment(&poses[segment.poses.clone()], &frames, options, &clock, &pose_topic, file)
                .map(|plan| Plan { instruction, ..plan });
            (segment.id, plan)
        })
        .collect();
    let wanted: Vec<u64> = planned.iter().filter_map(|(_, p)| p.as_ref().ok()).flat_map(|p| p.frames.clone()).collect();
    let fetched = scan.fetch(file, &bytes, &wanted)?;
    let mut encoded: HashMap<u64, Arc<[u8]>> = HashMap::new();
    for ordinal in &wanted {
        if !encoded.contains_key(ordinal) {
            let image = frame_bytes(&camera_schema, &fetched[ordinal], options.jpeg_quality)
                .map_err(|e| at(InputProblem::UnreadableImage, format!("camera `{camera}`, message {ordinal}: {e}")))?;
            encoded.insert(*ordinal, image.into());
        }
    }

    Ok(planned
        .into_iter()
        .map(|(id, plan)| {
            let result = plan.and_then(|plan| {
                let location = Location::file(file).record(&id);
                check_episode(&plan.instruction, &plan.actions, plan.frames.len(), &location, "actions").map_err(
                    |e| match e.problem() {
                        Some(InputProblem::EmptyInstruction) => FnavError::input(
                            InputProblem::EmptyInstruction,
                            location.clone().field("instruction"),
                            format!(
                                "no instruction: give it in an `{}` metadata record (key `{}`), a segment marker's \
                                 text or an instructions= file",
                                INSTRUCTION_METADATA.0, INSTRUCTION_METADATA.1
                            ),
                        ),
                        _ => e,
                    },
                )?;
                Ok(episode(&id, plan, &encoded, file, &camera, &pose_topic, reordered))
            });
            Made { id, result }
        })
        .collect())
}

/// The topic for a role: the one named, or the only one with a fitting schema.
fn choose_topic(scan: &Scan, named: Option<&str>, schemas: &[&str], role: &str, file: &Path) -> Result<String> {
    let error =
        |message: String| FnavError::input(InputProblem::MissingTopic, Location::file(file).field(role), message);
    let expected = schemas.join(" or ");
    if let Some(topic) = named {
        let channels = scan.channels_of(topic);
        return match channels.first() {
            None => Err(error(format!("no topic `{topic}` ({role}=); {}", scan.describe_topics()))),
            Some((channel, _)) if !schemas.contains(&channel.schema.as_str()) => {
                Err(error(format!("topic `{topic}` has schema `{}`, not {expected}", channel.schema)))
            }
            Some(_) => Ok(topic.to_string()),
        };
    }
    match scan.topics_with(schemas)[..] {
        [] => Err(error(format!("no {role} topic ({expected}); {}", scan.describe_topics()))),
        [topic] => Ok(topic.to_string()),
        ref several => {
            Err(error(format!("several {role} topics ({}); choose one with {role}=TOPIC", several.join(", "))))
        }
    }
}

fn check_cdr(channel: &bag::Channel, topic: &str, file: &Path) -> Result<()> {
    if channel.encoding != "cdr" {
        return Err(FnavError::input(
            InputProblem::BadRecording,
            Location::file(file).field(topic),
            format!("topic `{topic}` is encoded as `{}`, not `cdr` (a ROS 2 bag's encoding)", channel.encoding),
        ));
    }
    Ok(())
}

/// How many messages come before one with an earlier time.
fn out_of_order<T>(timed: &[(i64, T)]) -> usize {
    timed.windows(2).filter(|w| w[1].0 < w[0].0).count()
}

/// A topic's decoded messages with their times (header stamps, or log times), in file order.
fn timed<T>(
    scan: &Scan,
    topic: &str,
    file: &Path,
    log_time: bool,
    reordered: &mut usize,
    decode: impl Fn(&str, &[u8]) -> cdr::CdrResult<(i64, T)>,
) -> Result<Vec<(i64, T)>> {
    let mut out = Vec::new();
    for (channel, messages) in scan.channels_of(topic) {
        check_cdr(channel, topic, file)?;
        for message in messages {
            // The scan keeps the data of the chosen topics' messages; a message without it means
            // the recording's channel records contradict each other (a damaged file).
            let data = message.data.as_deref().ok_or_else(|| {
                FnavError::input(
                    InputProblem::BadRecording,
                    Location::file(file).field(topic),
                    format!(
                        "topic `{topic}`, message {} (log time {}): its channel records disagree (a damaged recording)",
                        message.ordinal, message.log_time
                    ),
                )
            })?;
            let (stamp, value) = decode(&channel.schema, data).map_err(|e| {
                FnavError::input(
                    InputProblem::BadRecording,
                    Location::file(file).field(topic),
                    format!("topic `{topic}`, message {} (log time {}): {e}", message.ordinal, message.log_time),
                )
            })?;
            out.push((if log_time { message.log_time as i64 } else { stamp }, value));
        }
    }
    *reordered += out_of_order(&out);
    Ok(out)
}

/// A part of a recording that becomes one episode.
struct Segment {
    id: String,
    /// Its range of the time-sorted poses.
    poses: std::ops::Range<usize>,
    text: Option<String>,
}

fn segments(scan: &Scan, options: &Options, id: &str, file: &Path, poses: &[(i64, Pose2)]) -> Result<Vec<Segment>> {
    let Some(topic) = options.segments.as_deref() else {
        return Ok(vec![Segment { id: id.to_string(), poses: 0..poses.len(), text: None }]);
    };
    choose_topic(scan, Some(topic), &[TEXT_SCHEMA], "segments", file)?;
    let mut reordered = 0;
    let mut markers = timed(scan, topic, file, true, &mut reordered, |_, data| cdr::text(data).map(|text| (0, text)))?;
    markers.sort_by_key(|m| m.0);
    if markers.is_empty() {
        return Err(FnavError::input(
            InputProblem::MissingTopic,
            Location::file(file).field("segments"),
            format!("the segment topic `{topic}` has no messages"),
        ));
    }
    let starts: Vec<usize> = markers.iter().map(|(t, _)| poses.partition_point(|p| p.0 < *t)).collect();
    Ok(markers
        .into_iter()
        .enumerate()
        .map(|(k, (_, text))| {
            let end = starts.get(k + 1).copied().unwrap_or(poses.len());
            Segment { id: format!("{id}/{k}"), poses: starts[k]..end.max(starts[k]), text: Some(text) }
        })
        .collect())
}

/// A segment's discrete episode before its frames are fetched.
struct Plan {
    instruction: String,
    actions: Vec<u8>,
    /// The message ordinal of each state's frame.
    frames: Vec<u64>,
    frame_lag_max: f64,
    deviation_max: f64,
    deviation_mean: f64,
    poses: usize,
    start: i64,
    end: i64,
}

fn plan_segment(
    poses: &[(i64, Pose2)],
    frames: &[(i64, u64)],
    options: &Options,
    clock: &Clock,
    pose_topic: &str,
    file: &Path,
) -> Result<Plan> {
    let error = |problem, message: String| FnavError::input(problem, Location::file(file).field(pose_topic), message);
    if poses.len() < 2 {
        return Err(error(InputProblem::MissingTopic, format!("{} pose message(s): nothing to follow", poses.len())));
    }
    if let Some(w) = poses.windows(2).find(|w| (w[1].0 - w[0].0) as f64 / 1e9 > options.max_pose_gap) {
        return Err(error(
            InputProblem::TimeGap,
            format!(
                "no pose on `{pose_topic}` from {} to {} ({:.3} s, over max_pose_gap={} s); the episode is not split, \
                 since each part would follow only part of its instruction",
                clock.at(w[0].0),
                clock.at(w[1].0),
                (w[1].0 - w[0].0) as f64 / 1e9,
                options.max_pose_gap
            ),
        ));
    }
    check_pose_jumps(poses, options.max_pose_jump, clock, pose_topic, file)?;
    let discrete = discretise(poses, options.sizes);
    if discrete.actions.len() == 1 {
        return Err(error(
            InputProblem::BadAction,
            format!(
                "the robot never moved a whole step ({} m or {}°) from {} to {}",
                options.sizes.forward,
                options.sizes.turn.to_degrees(),
                clock.at(poses[0].0),
                clock.at(poses[poses.len() - 1].0)
            ),
        ));
    }
    let mut chosen = Vec::with_capacity(discrete.state_times.len());
    let mut lag_max = 0f64;
    for (k, &t) in discrete.state_times.iter().enumerate() {
        let after = frames.partition_point(|f| f.0 < t);
        #[allow(clippy::expect_used)] // frames is not empty (checked above), so one neighbour exists
        let nearest = [after.checked_sub(1), (after < frames.len()).then_some(after)]
            .into_iter()
            .flatten()
            .min_by_key(|&i| (frames[i].0 - t).abs())
            .expect("there are frames");
        let lag = (frames[nearest].0 - t).abs() as f64 / 1e9;
        if lag > options.max_frame_gap {
            return Err(error(
                InputProblem::TimeGap,
                format!(
                    "step {k} at {} has no camera frame within max_frame_gap={} s (the nearest is {lag:.3} s away): \
                     frames dropped",
                    clock.at(t),
                    options.max_frame_gap
                ),
            ));
        }
        lag_max = lag_max.max(lag);
        chosen.push(frames[nearest].1);
    }
    Ok(Plan {
        instruction: String::new(),
        actions: discrete.actions,
        frames: chosen,
        frame_lag_max: lag_max,
        deviation_max: discrete.deviation_max,
        deviation_mean: discrete.deviation_mean,
        poses: poses.len(),
        start: poses[0].0,
        end: poses[poses.len() - 1].0,
    })
}

/// Every pose finite and within `max_jump` metres of the one before: this bounds the discrete
/// episode at `max_jump / forward + 1` forward steps and half a turn of turns per pose.
fn check_pose_jumps(poses: &[(i64, Pose2)], max_jump: f64, clock: &Clock, pose_topic: &str, file: &Path) -> Result<()> {
    let error =
        |message: String| FnavError::input(InputProblem::PoseJump, Location::file(file).field(pose_topic), message);
    for (k, (t, pose)) in poses.iter().enumerate() {
        if !(pose.x.is_finite() && pose.y.is_finite() && pose.yaw.is_finite()) {
            return Err(error(format!(
                "the pose at {} is not finite (x {}, y {}, yaw {})",
                clock.at(*t),
                pose.x,
                pose.y,
                pose.yaw
            )));
        }
        if k == 0 {
            continue;
        }
        let (before_t, before) = poses[k - 1];
        let jump = (pose.x - before.x).hypot(pose.y - before.y);
        // Finite poses: the jump is finite or (overflowed) infinite, never NaN.
        if jump > max_jump {
            return Err(error(format!(
                "the pose jumps {jump:.3} m from {} to {} (over max_pose_jump={max_jump} m): an odometry reset or \
                 a glitch; raise max_pose_jump= if the robot really moved that far between two poses",
                clock.at(before_t),
                clock.at(*t)
            )));
        }
    }
    Ok(())
}

/// A frame's encoded bytes: compressed frames as they are, raw ones encoded to JPEG.
fn frame_bytes(schema: &str, message: &[u8], quality: u8) -> std::result::Result<Vec<u8>, String> {
    let (_, picture) = cdr::stamped_picture(schema, message)?;
    match picture {
        Picture::Compressed { data, .. } => Ok(data.to_vec()),
        Picture::Raw { width, height, encoding, big_endian: _, step, data } => {
            let (color, channels) = match encoding.as_str() {
                "rgb8" => (jpeg_encoder::ColorType::Rgb, 3),
                "bgr8" => (jpeg_encoder::ColorType::Bgr, 3),
                "rgba8" => (jpeg_encoder::ColorType::Rgba, 4),
                "bgra8" => (jpeg_encoder::ColorType::Bgra, 4),
                "mono8" => (jpeg_encoder::ColorType::Luma, 1),
                other => return Err(format!("image encoding `{other}` is not rgb8, bgr8, rgba8, bgra8 or mono8")),
            };
            if width == 0 || height == 0 {
                return Err(format!("a {width}×{height} image holds no pixels"));
            }
            let (w, h) = (u16::try_from(width), u16::try_from(height));
            let (Ok(w), Ok(h)) = (w, h) else { return Err(format!("a {width}×{height} image is too large for JPEG")) };
            let row = width as usize * channels;
            if (step as usize) < row || data.len() < step as usize * height as usize {
                return Err(format!(
                    "{width}×{height} {encoding} needs {row}-byte rows; step is {step} and data {} bytes",
                    data.len()
                ));
            }
            let packed: Vec<u8> =
                data.chunks(step as usize).take(height as usize).flat_map(|r| &r[..row]).copied().collect();
            let mut out = Vec::new();
            jpeg_encoder::Encoder::new(&mut out, quality)
                .encode(&packed, w, h, color)
                .map_err(|e| format!("cannot encode as JPEG: {e}"))?;
            Ok(out)
        }
    }
}

fn episode(
    id: &str,
    plan: Plan,
    encoded: &HashMap<u64, Arc<[u8]>>,
    file: &Path,
    camera: &str,
    pose_topic: &str,
    reordered: usize,
) -> (Trajectory, Episode) {
    let frames = plan
        .frames
        .iter()
        .enumerate()
        .map(|(k, ordinal)| {
            let bytes = encoded[ordinal].clone();
            // Undecodable bytes are named .jpg here and refused by the build's frame check.
            let extension = if ImageFormat::sniff(&bytes) == Some(ImageFormat::Png) { "png" } else { "jpg" };
            FrameFile::in_memory(format!("{id}/{k:04}.{extension}"), bytes)
        })
        .collect();
    let report = serde_json::json!({
        "file": file.to_string_lossy(),
        "camera_topic": camera,
        "pose_topic": pose_topic,
        "start_time_ns": plan.start,
        "end_time_ns": plan.end,
        "poses": plan.poses,
        "deviation_max_m": plan.deviation_max,
        "deviation_mean_m": plan.deviation_mean,
        "frame_lag_max_s": plan.frame_lag_max,
        "reordered_messages": reordered,
    });
    let mut extra = Extra::new();
    extra.insert("ros2".into(), super::common::raw(&report));
    let trajectory = Trajectory { root: Arc::from(Path::new("")), frames };
    let episode = Episode {
        id: id.to_string(),
        trajectory: 0,
        instruction: plan.instruction,
        actions: plan.actions,
        taken: None,
        scene_id: None,
        trajectory_id: None,
        extra,
        chat: None,
    };
    (trajectory, episode)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::cdr::tests::{odometry, Writer};
    use super::*;
    use crate::episode::{MOVE_FORWARD, STOP};

    /// A bag with 0.6 m of straight odometry at 10 Hz and a frame every 0.1 s whose bytes name it.
    fn write_bag(path: &Path, compression: Option<mcap::Compression>) {
        let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut writer = mcap::WriteOptions::new().compression(compression).chunk_size(Some(512)).create(file).unwrap();
        let odom = writer.add_schema("nav_msgs/msg/Odometry", "ros2msg", b"").unwrap();
        let image = writer.add_schema("sensor_msgs/msg/CompressedImage", "ros2msg", b"").unwrap();
        let odom = writer.add_channel(odom, "/odom", "cdr", &BTreeMap::new()).unwrap();
        let camera = writer.add_channel(image, "/camera", "cdr", &BTreeMap::new()).unwrap();
        for i in 0..=12u32 {
            let t = i as i64 * 100_000_000;
            let header = |channel_id| mcap::records::MessageHeader {
                channel_id,
                sequence: i,
                log_time: t as u64,
                publish_time: t as u64,
            };
            writer.write_to_known_channel(&header(odom), &odometry(t, i as f64 * 0.05, 0.0, 0.0)).unwrap();
            let mut frame = Writer::new();
            frame.header(t).string("jpeg").bytes(format!("frame {i}").as_bytes());
            writer.write_to_known_channel(&header(camera), &frame.0).unwrap();
        }
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "fnav".into(),
                metadata: BTreeMap::from([("instruction".into(), "go ahead".into())]),
            })
            .unwrap();
        writer.finish().unwrap();
    }

    #[test]
    fn a_bag_becomes_an_episode_with_the_nearest_frames() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        for (name, compression) in [("plain", None), ("zstd", Some(mcap::Compression::Zstd))] {
            let path = dir.path().join(format!("{name}.mcap"));
            write_bag(&path, compression);
            let spec = SourceSpec::parse(&format!("ros2:{}", path.display())).unwrap();
            let (_, read) = crate::readers::read_back(&spec, crate::readers::source::OnError::Fail).unwrap();
            let (trajectory, episodes) = &read[0];
            let episode = &episodes[0];
            assert_eq!(episode.id, name);
            assert_eq!(episode.instruction, "go ahead");
            assert_eq!(episode.actions, vec![MOVE_FORWARD, MOVE_FORWARD, STOP]);
            // The states are at 0, 0.25 and 0.5 m: 0.0 s, 0.5 s and 1.0 s.
            let frames: Vec<&[u8]> = trajectory.frames.iter().map(|f| &f.bytes.as_ref().unwrap()[..]).collect();
            assert_eq!(frames, vec![&b"frame 0"[..], b"frame 5", b"frame 10"]);
        }
    }

    #[test]
    fn recording_ids_are_paths_under_the_folder_without_the_extension() {
        assert_eq!(recording_id(Path::new("/r"), Path::new("/r/day1/walk_03.mcap")), "day1/walk_03");
        assert_eq!(recording_id(Path::new("/r"), Path::new("/r/a.b.mcap")), "a.b");
    }
}
