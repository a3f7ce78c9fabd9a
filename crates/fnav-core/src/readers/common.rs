//! Helpers every reader shares: reading (gzipped) JSON with precise error positions, typed
//! field access that names the field, and paths that must stay inside their root.
//!
//! Why one module of ~560 lines (a fifth of it tests): every reader needs all of these, and the
//! streamed JSON list and its error positions are one serde visitor.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

use serde_json::{Map, Value};

use crate::error::{FnavError, InputProblem, IoContext, Location, Result};

/// Reads a file, gunzipping it when its name ends in `.gz`.
pub fn read_maybe_gzipped(path: &Path) -> Result<Vec<u8>> {
    let raw = std::fs::read(path).at(path)?;
    if path.extension().is_some_and(|e| e == "gz") {
        let mut out = Vec::with_capacity(raw.len() * 4);
        flate2::read::MultiGzDecoder::new(raw.as_slice()).read_to_end(&mut out).map_err(|e| {
            FnavError::input(
                InputProblem::Gzip,
                Location::file(path),
                format!("truncated or corrupt gzip stream ({e}); re-download or re-compress the file"),
            )
        })?;
        Ok(out)
    } else {
        Ok(raw)
    }
}

fn json_error(path: &Path, line_offset: usize, err: &serde_json::Error) -> FnavError {
    let line = err.line() + line_offset;
    if err.is_data() {
        return FnavError::input(
            InputProblem::WrongType,
            Location::file(path).record(format!("line {line}")),
            format!("unexpected JSON structure at line {line}, column {}: {err}", err.column()),
        );
    }
    FnavError::input(
        InputProblem::Json,
        Location::file(path).record(format!("line {line}")),
        format!("malformed JSON at line {line}, column {}: {err}", err.column()),
    )
}

/// One streamed record parsed as a JSON value. Its raw text passed the stream's syntax check, but
/// a number can still be out of a float's range (`1e400`, which Python's `json` reads as
/// infinity): that is a typed error naming `location`'s file and record and the field, never a
/// panic.
pub fn parse_record(raw: &serde_json::value::RawValue, location: Location) -> Result<Value> {
    serde_json::from_str(raw.get()).map_err(|err| unparsable_record(raw, location, &err))
}

fn unparsable_record(raw: &serde_json::value::RawValue, location: Location, err: &serde_json::Error) -> FnavError {
    let location = match unparsable_member(raw) {
        Some(field) => location.field(field),
        None => location,
    };
    FnavError::input(
        InputProblem::Json,
        location,
        format!("the value cannot be read ({err}): a number out of range, or JSON that only parses as raw text"),
    )
}

/// A string member of a raw object, read without parsing the object's other members (so a record
/// that cannot be read whole still tells which episode it belongs to).
pub fn raw_string_member(raw: &serde_json::value::RawValue, key: &str) -> Option<String> {
    let object: std::collections::BTreeMap<String, Box<serde_json::value::RawValue>> =
        serde_json::from_str(raw.get()).ok()?;
    serde_json::from_str(object.get(key)?.get()).ok()
}

/// The path (`goals[0].position`) of the member of a raw object or array that does not parse as
/// a JSON value, found by parsing its members as raw text one level at a time (error path only).
fn unparsable_member(raw: &serde_json::value::RawValue) -> Option<String> {
    use serde_json::value::RawValue;

    let text = raw.get().trim_start();
    let members: Vec<(String, Box<RawValue>)> = if text.starts_with('{') {
        let object: std::collections::BTreeMap<String, Box<RawValue>> = serde_json::from_str(text).ok()?;
        object.into_iter().collect()
    } else if text.starts_with('[') {
        let items: Vec<Box<RawValue>> = serde_json::from_str(text).ok()?;
        items.into_iter().enumerate().map(|(i, item)| (format!("[{i}]"), item)).collect()
    } else {
        return None;
    };
    let (name, member) =
        members.into_iter().find(|(_, member)| serde_json::from_str::<Value>(member.get()).is_err())?;
    Some(match unparsable_member(&member) {
        Some(inner) if inner.starts_with('[') => format!("{name}{inner}"),
        Some(inner) => format!("{name}.{inner}"),
        None => name,
    })
}

/// Opens a file for streaming, gunzipping it when its name ends in `.gz`.
fn open_maybe_gzipped(path: &Path) -> Result<Box<dyn std::io::BufRead>> {
    let file = std::io::BufReader::with_capacity(1 << 16, std::fs::File::open(path).at(path)?);
    if path.extension().is_some_and(|e| e == "gz") {
        Ok(Box::new(std::io::BufReader::with_capacity(1 << 16, flate2::bufread::MultiGzDecoder::new(file))))
    } else {
        Ok(Box::new(file))
    }
}

/// Streams the elements of a JSON list (the whole document, or the member `key` of a top-level
/// object, whose other members are skipped) to `each`, one raw element at a time, so memory
/// does not grow with the file: ScaleVLN's and DAgger's annotation files run to hundreds of MB.
/// An error from `each` stops the stream and is returned as it is.
pub fn stream_json_list(
    path: &Path,
    key: Option<&str>,
    each: impl FnMut(usize, &serde_json::value::RawValue) -> Result<()>,
) -> Result<()> {
    use serde::de::DeserializeSeed;

    let reader = open_maybe_gzipped(path)?;
    let mut de = serde_json::Deserializer::from_reader(reader);
    let mut stream = ListStream { each, key, found: key.is_none(), failed: None };
    let parsed = match key {
        None => (&mut stream).deserialize(&mut de),
        Some(_) => ObjectMember(&mut stream).deserialize(&mut de),
    };
    let parsed = parsed.and_then(|_| de.end());
    if let Some(err) = stream.failed {
        return Err(err);
    }
    parsed.map_err(|e| stream_error(path, &e))?;
    if !stream.found {
        return Err(FnavError::input(
            InputProblem::MissingField,
            Location::file(path).field(key.unwrap_or_default()),
            format!("no `{}` list in the file", key.unwrap_or_default()),
        ));
    }
    Ok(())
}

/// A gzip failure surfaces through serde_json as an I/O error; name it as one.
fn stream_error(path: &Path, err: &serde_json::Error) -> FnavError {
    if err.is_io() {
        return FnavError::input(
            InputProblem::Gzip,
            Location::file(path),
            format!("cannot read the file ({err}); if it is gzipped, it is truncated or corrupt: re-download it"),
        );
    }
    if err.is_eof() {
        return FnavError::input(
            InputProblem::Json,
            Location::file(path).record(format!("line {}", err.line())),
            format!("the JSON ends early, at line {}, column {}: the file is truncated", err.line(), err.column()),
        );
    }
    json_error(path, 0, err)
}

struct ListStream<'k, F> {
    each: F,
    key: Option<&'k str>,
    found: bool,
    /// The reader's own error, kept whole while serde unwinds with a placeholder.
    failed: Option<FnavError>,
}

impl<'de, F> serde::de::DeserializeSeed<'de> for &mut ListStream<'_, F>
where
    F: FnMut(usize, &serde_json::value::RawValue) -> Result<()>,
{
    type Value = ();

    fn deserialize<D: serde::Deserializer<'de>>(self, de: D) -> std::result::Result<(), D::Error> {
        de.deserialize_seq(self)
    }
}

impl<'de, F> serde::de::Visitor<'de> for &mut ListStream<'_, F>
where
    F: FnMut(usize, &serde_json::value::RawValue) -> Result<()>,
{
    type Value = ();

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self.key {
            Some(key) => write!(f, "a list under `{key}`"),
            None => f.write_str("a JSON list"),
        }
    }

    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<(), A::Error> {
        let mut i = 0;
        while let Some(raw) = seq.next_element::<Box<serde_json::value::RawValue>>()? {
            if let Err(err) = (self.each)(i, &raw) {
                self.failed = Some(err);
                return Err(serde::de::Error::custom("stopped by the reader"));
            }
            i += 1;
        }
        Ok(())
    }
}

/// A top-level object whose member `key` is streamed and whose other members are skipped.
struct ObjectMember<'s, 'k, F>(&'s mut ListStream<'k, F>);

impl<'de, F> serde::de::DeserializeSeed<'de> for ObjectMember<'_, '_, F>
where
    F: FnMut(usize, &serde_json::value::RawValue) -> Result<()>,
{
    type Value = ();

    fn deserialize<D: serde::Deserializer<'de>>(self, de: D) -> std::result::Result<(), D::Error> {
        de.deserialize_map(self)
    }
}

impl<'de, F> serde::de::Visitor<'de> for ObjectMember<'_, '_, F>
where
    F: FnMut(usize, &serde_json::value::RawValue) -> Result<()>,
{
    type Value = ();

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "an object with a `{}` list", self.0.key.unwrap_or_default())
    }

    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> std::result::Result<(), A::Error> {
        while let Some(name) = map.next_key::<String>()? {
            if Some(name.as_str()) == self.0.key && !self.0.found {
                self.0.found = true;
                map.next_value_seed(&mut *self.0)?;
            } else {
                map.next_value::<serde::de::IgnoredAny>()?;
            }
        }
        Ok(())
    }
}

/// Streams JSON Lines to `each`: one value per non-empty line, with its 1-based line number.
pub fn stream_json_lines(path: &Path, mut each: impl FnMut(usize, Value) -> Result<()>) -> Result<()> {
    use std::io::BufRead;

    let mut reader = open_maybe_gzipped(path)?;
    let mut line = Vec::new();
    let mut number = 0;
    loop {
        line.clear();
        let n = reader.read_until(b'\n', &mut line).map_err(|e| {
            let err = serde_json::Error::io(e);
            stream_error(path, &err)
        })?;
        if n == 0 {
            return Ok(());
        }
        number += 1;
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let text = line.strip_suffix(b"\n").unwrap_or(&line);
        let value = serde_json::from_slice(text).map_err(|e| {
            let record = Location::file(path).record(format!("line {number}"));
            match serde_json::from_slice::<Box<serde_json::value::RawValue>>(text) {
                Ok(raw) => unparsable_record(&raw, record, &e), // valid syntax, a value out of range
                Err(_) => json_error(path, number - 1, &e),
            }
        })?;
        each(number, value)?;
    }
}

/// Parses a whole JSON document (gzipped or not).
pub fn read_json(path: &Path) -> Result<Value> {
    read_json_as(path)
}

/// Parses a whole JSON document into a typed value; large inputs use this with
/// `Box<RawValue>` records so that no full value tree is ever built.
pub fn read_json_as<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = read_maybe_gzipped(path)?;
    serde_json::from_slice(&bytes).map_err(|e| json_error(path, 0, &e))
}

/// A JSON value as raw text (for kept fields made up by a reader).
#[allow(clippy::expect_used)] // a parsed Value always serialises
pub fn raw(value: &Value) -> Box<serde_json::value::RawValue> {
    serde_json::value::to_raw_value(value).expect("a JSON value serialises")
}

/// Typed access to the fields of one JSON record, naming the file, record and field on error.
pub struct Record<'a> {
    pub object: &'a Map<String, Value>,
    pub location: Location,
}

impl<'a> Record<'a> {
    pub fn new(value: &'a Value, location: Location) -> Result<Self> {
        match value.as_object() {
            Some(object) => Ok(Record { object, location }),
            None => Err(FnavError::input(
                InputProblem::WrongType,
                location,
                format!("expected a JSON object, found {}", type_name(value)),
            )),
        }
    }

    pub fn at(&self, field: &str) -> Location {
        self.location.clone().field(field)
    }

    pub fn error(&self, problem: InputProblem, field: &str, message: impl Into<String>) -> FnavError {
        FnavError::input(problem, self.at(field), message)
    }

    pub fn get(&self, field: &str) -> Option<&'a Value> {
        self.object.get(field).filter(|v| !v.is_null())
    }

    pub fn require(&self, field: &str) -> Result<&'a Value> {
        self.get(field).ok_or_else(|| self.error(InputProblem::MissingField, field, "required field is missing"))
    }

    fn wrong_type(&self, field: &str, expected: &str, found: &Value) -> FnavError {
        self.error(InputProblem::WrongType, field, format!("expected {expected}, found {}", type_name(found)))
    }

    pub fn str(&self, field: &str) -> Result<&'a str> {
        let value = self.require(field)?;
        value.as_str().ok_or_else(|| self.wrong_type(field, "a string", value))
    }

    pub fn array(&self, field: &str) -> Result<&'a Vec<Value>> {
        let value = self.require(field)?;
        value.as_array().ok_or_else(|| self.wrong_type(field, "an array", value))
    }

    pub fn object(&self, field: &str) -> Result<Record<'a>> {
        let value = self.require(field)?;
        Record::new(value, self.at(field))
    }

    /// An id that may be written as a number (R2R) or a string (RxR).
    pub fn id(&self, field: &str) -> Result<String> {
        let value = self.require(field)?;
        match value {
            Value::String(s) if !s.is_empty() => Ok(s.clone()),
            Value::Number(n) => Ok(n.to_string()),
            other => Err(self.wrong_type(field, "a non-empty string or an integer", other)),
        }
    }

    /// A list of action ids, each checked to be one of the four actions.
    pub fn actions(&self, field: &str) -> Result<Vec<i64>> {
        let items = self.array(field)?;
        items
            .iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_i64().ok_or_else(|| {
                    self.error(
                        InputProblem::WrongType,
                        &format!("{field}[{i}]"),
                        format!("expected an integer action, found {}", type_name(v)),
                    )
                })
            })
            .collect()
    }
}

pub fn type_name(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// Checks that an action id is one of STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT.
pub fn check_action(value: i64, location: impl FnOnce() -> Location) -> Result<u8> {
    if (0..4).contains(&value) {
        Ok(value as u8)
    } else {
        Err(FnavError::input(
            InputProblem::BadAction,
            location(),
            format!("action {value} is not one of 0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT"),
        ))
    }
}

/// Actions in the convention StreamVLN and LeRobot (InternData-N1) files share: one per frame,
/// `raw[0]` a dummy −1 (no action leads to the first frame), `raw[k]` the action taken after
/// frame k−1, and the STOP after the last frame implied. Returns the episode model's actions
/// (`actions[k]` taken after frame k, STOP last). `at(field)` names a field's location;
/// `writer` names the format in messages.
pub fn dummy_first_actions(raw: &[i64], writer: &str, at: impl Fn(&str) -> Location) -> Result<Vec<u8>> {
    if raw.first().is_some_and(|&a| a != -1) {
        return Err(FnavError::input(
            InputProblem::BadAction,
            at("actions[0]"),
            format!("{} where {writer} writes -1 (no action leads to the first frame)", raw[0]),
        ));
    }
    let mut actions = Vec::with_capacity(raw.len());
    for (k, a) in raw.iter().enumerate().skip(1) {
        let field = format!("actions[{k}]");
        let action = check_action(*a, || at(&field))?;
        if action == crate::episode::STOP {
            return Err(FnavError::input(
                InputProblem::BadAction,
                at(&field),
                format!("STOP inside the actions list ({writer} implies the STOP after the last frame)"),
            ));
        }
        actions.push(action);
    }
    actions.push(crate::episode::STOP);
    Ok(actions)
}

/// Joins `relative` onto `root`, refusing absolute paths and `..` that climb out of `root`.
pub fn resolve_under(root: &Path, relative: &str, location: impl FnOnce() -> Location) -> Result<PathBuf> {
    let rel = Path::new(relative);
    let mut depth = 0usize;
    let mut escapes = rel.is_absolute();
    for component in rel.components() {
        match component {
            Component::Normal(_) => depth += 1,
            Component::ParentDir => {
                if depth == 0 {
                    escapes = true;
                    break;
                }
                depth -= 1;
            }
            Component::CurDir => {}
            Component::RootDir | Component::Prefix(_) => escapes = true,
        }
    }
    if escapes {
        return Err(FnavError::input(
            InputProblem::PathEscapesRoot,
            location(),
            format!("path `{relative}` escapes its source root {}", root.display()),
        ));
    }
    Ok(root.join(rel))
}

/// Refuses what is not a regular file (a FIFO would block the build, a device read forever); a
/// symbolic link counts as what it points to.
pub fn check_regular_file(path: &Path, location: impl FnOnce() -> Location) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(meta) if !meta.is_file() => Err(FnavError::input(
            InputProblem::MissingFile,
            location(),
            format!("{} is not a regular file ({:?})", path.display(), meta.file_type()),
        )),
        _ => Ok(()), // a missing file is reported by whoever opens it, with its own words
    }
}

/// [`check_regular_file`], and a symbolic link must resolve inside `root` (the source root the
/// README promises paths stay in).
pub fn check_regular_file_under(root: &Path, path: &Path, location: impl Fn() -> Location) -> Result<()> {
    check_regular_file(path, &location)?;
    if std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink()) {
        let (real, real_root) = (std::fs::canonicalize(path).at(path)?, std::fs::canonicalize(root).at(root)?);
        if !real.starts_with(&real_root) {
            return Err(FnavError::input(
                InputProblem::PathEscapesRoot,
                location(),
                format!("{} links to {}, outside its source root {}", path.display(), real.display(), root.display()),
            ));
        }
    }
    Ok(())
}

/// The frame number in a file name: `step_0012_MOVE_FORWARD.png` → 12, `005.jpg` → 5.
pub fn frame_number(file_name: &str) -> Option<u64> {
    let stem = file_name.rsplit_once('.').map_or(file_name, |(s, _)| s);
    let digits = match stem.strip_prefix("step_") {
        Some(rest) => rest.split('_').next().unwrap_or(""),
        None => stem,
    };
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The action a steps-layout file name carries: `step_0012_MOVE_FORWARD.png` → Some(1).
pub fn action_in_step_name(file_name: &str) -> Option<u8> {
    let stem = file_name.rsplit_once('.').map_or(file_name, |(s, _)| s);
    let rest = stem.strip_prefix("step_")?;
    let (_, action) = rest.split_once('_')?;
    crate::episode::action_from_name(action)
}

/// Lists a directory's image files (jpg, jpeg, png), sorted by frame number then name.
pub fn list_frames(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).at(dir)? {
        let entry = entry.at(dir)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let lower = name.to_ascii_lowercase();
        if lower.ends_with(".jpg") || lower.ends_with(".jpeg") || lower.ends_with(".png") {
            files.push((name, entry.path()));
        }
    }
    files.sort_by(|a, b| (frame_number(&a.0), &a.0).cmp(&(frame_number(&b.0), &b.0)));
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(text: &str) -> Box<serde_json::value::RawValue> {
        serde_json::from_str(text).expect("valid JSON syntax")
    }

    #[test]
    fn a_number_out_of_range_is_an_error_naming_its_field() {
        let location = Location::file("eps.json").record("episodes[3]");
        for (text, field) in [
            (r#"{"episode_id": 1, "extra": 1e400}"#, Some("extra")),
            (r#"{"goals": [{"position": [0, -1e999, 2]}]}"#, Some("goals[0].position[1]")),
            (r#"[1, {"a": 1e400}]"#, Some("[1].a")),
            ("1e400", None),
        ] {
            let err = parse_record(&raw(text), location.clone()).expect_err(text);
            assert_eq!(err.problem(), Some(InputProblem::Json), "{text}");
            let message = err.to_string();
            assert!(message.contains("eps.json, record episodes[3]"), "{message}");
            match field {
                Some(field) => assert!(message.contains(&format!("field `{field}`")), "{message}"),
                None => assert!(!message.contains("field"), "{message}"),
            }
        }
        let value = parse_record(&raw(r#"{"x": 1e300}"#), location).expect("in range");
        assert_eq!(value["x"].as_f64(), Some(1e300));
    }

    #[test]
    fn a_string_member_is_read_past_an_unreadable_neighbour() {
        assert_eq!(raw_string_member(&raw(r#"{"id": "7/003.jpg", "x": 1e400}"#), "id").as_deref(), Some("7/003.jpg"));
        assert_eq!(raw_string_member(&raw(r#"{"id": 7}"#), "id"), None);
        assert_eq!(raw_string_member(&raw("[1]"), "id"), None);
    }

    #[test]
    fn a_json_line_out_of_range_names_its_line_and_field() -> Result<()> {
        let dir = crate::readers::spill::ScratchDir::create()?;
        let path = dir.path().join("steps.jsonl");
        std::fs::write(&path, "{\"a\": 1}\n{\"id\": \"1/0.jpg\", \"b\": {\"c\": 1e400}}\n").at(&path)?;
        let err = stream_json_lines(&path, |_, _| Ok(())).expect_err("out of range");
        assert!(err.to_string().contains("record line 2, field `b.c`"), "{err}");
        Ok(())
    }

    fn streamed(path: &Path, key: Option<&str>) -> Result<Vec<String>> {
        let mut got = Vec::new();
        stream_json_list(path, key, |i, raw| {
            got.push(format!("{i}:{}", raw.get()));
            Ok(())
        })?;
        Ok(got)
    }

    #[test]
    fn lists_stream_element_by_element_from_plain_gzipped_and_keyed_files() {
        use std::io::Write;
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let plain = dir.path().join("a.json");
        std::fs::write(&plain, br#"[{"id": 1}, [2, 3], "four"]"#).unwrap();
        assert_eq!(streamed(&plain, None).unwrap(), ["0:{\"id\": 1}", "1:[2, 3]", "2:\"four\""]);
        let keyed = dir.path().join("b.json.gz");
        let mut gz = flate2::write::GzEncoder::new(std::fs::File::create(&keyed).unwrap(), Default::default());
        gz.write_all(br#"{"instruction_vocab": {"word_list": ["a"]}, "episodes": [{"episode_id": 7}], "x": 1}"#)
            .unwrap();
        gz.finish().unwrap();
        assert_eq!(streamed(&keyed, Some("episodes")).unwrap(), ["0:{\"episode_id\": 7}"]);
        let e = streamed(&keyed, Some("missing")).unwrap_err();
        assert_eq!(e.problem(), Some(InputProblem::MissingField), "{e}");
    }

    #[test]
    fn a_bad_stream_names_what_is_wrong_and_a_reader_error_comes_back_whole() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let path = dir.path().join("a.json");
        std::fs::write(&path, b"[1, 2,\n 3").unwrap();
        let e = streamed(&path, None).unwrap_err();
        assert_eq!(e.problem(), Some(InputProblem::Json));
        assert!(e.to_string().contains("truncated") && e.to_string().contains("line 2"), "{e}");
        std::fs::write(&path, b"{\"a\": 1}").unwrap();
        assert_eq!(streamed(&path, None).unwrap_err().problem(), Some(InputProblem::WrongType));
        std::fs::write(&path, b"[1, 2, 3]").unwrap();
        let mut seen = 0;
        let e = stream_json_list(&path, None, |i, _| {
            seen += 1;
            if i == 1 {
                return Err(FnavError::input(InputProblem::BadAction, Location::file("x").record("[1]"), "no"));
            }
            Ok(())
        })
        .unwrap_err();
        assert_eq!((e.problem(), seen), (Some(InputProblem::BadAction), 2));
        let gz = dir.path().join("b.json.gz");
        std::fs::write(&gz, b"not gzip").unwrap();
        assert_eq!(streamed(&gz, None).unwrap_err().problem(), Some(InputProblem::Gzip));
    }

    #[test]
    fn frame_numbers_from_both_naming_schemes() {
        assert_eq!(frame_number("step_0012_MOVE_FORWARD.png"), Some(12));
        assert_eq!(frame_number("005.jpg"), Some(5));
        assert_eq!(frame_number("cover.jpg"), None);
        assert_eq!(action_in_step_name("step_0003_TURN_LEFT.jpg"), Some(2));
        assert_eq!(action_in_step_name("003.jpg"), None);
    }

    #[test]
    fn paths_that_climb_out_are_refused() {
        let root = Path::new("/data/src");
        let loc = || Location::file("x.json");
        assert_eq!(resolve_under(root, "a/../b.jpg", loc).unwrap(), root.join("a/../b.jpg"));
        for bad in ["../etc/passwd", "a/../../b", "/etc/passwd"] {
            let err = resolve_under(root, bad, loc).unwrap_err();
            assert_eq!(err.problem(), Some(InputProblem::PathEscapesRoot), "{bad}");
        }
    }

    #[test]
    fn truncated_gzip_names_the_file() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let path = dir.path().join("val_seen.json.gz");
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        std::io::Write::write_all(&mut enc, br#"{"episodes": [1, 2, 3, 4, 5, 6, 7, 8]}"#).unwrap();
        let bytes = enc.finish().unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = read_json(&path).unwrap_err();
        assert_eq!(err.problem(), Some(InputProblem::Gzip));
        assert!(err.to_string().contains("val_seen.json.gz"), "{err}");
    }

    #[test]
    fn malformed_json_reports_line_and_column() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let path = dir.path().join("train.json");
        std::fs::write(&path, "[\n {\"id\": 1},\n {\"id\": }\n]").unwrap();
        let err = read_json(&path).unwrap_err().to_string();
        assert!(err.contains("line 3, column"), "{err}");
    }
}
