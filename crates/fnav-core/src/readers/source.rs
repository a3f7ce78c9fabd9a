//! Source specifications (`KIND:PATH[,key=value...]`) and the error policy of a build.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::error::{FnavError, InputProblem, Location, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceKind {
    /// VLN-CE (R2R-CE, RxR-CE) episode files with ground truth and rendered frames.
    Vlnce,
    /// StreamVLN trajectory data (`annotations.json` + `images/<video>/rgb/NNN.jpg`).
    Streamvln,
    /// Per-step chat JSON/JSONL training files (JanusVLN / FutureNav).
    Chat,
    /// ROS 2 recordings (MCAP bags): camera and pose topics, discretised into VLN-CE actions.
    Ros2,
    /// LeRobot v2.1 roots (InternData-N1 VLN-CE): parquet actions, JPEG frames per camera.
    Lerobot,
}

/// Every kind, its name in a spec and the `key=value` options it takes besides `name` and
/// `prefix` (what each means: the kind's reader in `crate::readers`). The one list that parsing,
/// its messages and the manifest's names follow.
const KINDS: [(SourceKind, &str, &[&str]); 5] = [
    (SourceKind::Vlnce, "vlnce", &["gt", "frames", "layout", "languages"]),
    (SourceKind::Streamvln, "streamvln", &[]),
    (SourceKind::Chat, "chat", &["images"]),
    (
        SourceKind::Ros2,
        "ros2",
        &[
            "camera",
            "pose",
            "segments",
            "instructions",
            "time",
            "forward",
            "turn",
            "max_pose_gap",
            "max_pose_jump",
            "max_frame_gap",
            "jpeg_quality",
        ],
    ),
    (SourceKind::Lerobot, "lerobot", &["camera"]),
];

impl SourceKind {
    #[allow(clippy::expect_used)] // KINDS lists every variant (a test holds it)
    fn entry(self) -> &'static (SourceKind, &'static str, &'static [&'static str]) {
        KINDS.iter().find(|(kind, ..)| *kind == self).expect("every kind is in KINDS")
    }

    /// Its name in a spec (`vlnce` in `vlnce:PATH`).
    pub fn as_str(self) -> &'static str {
        self.entry().1
    }

    /// The `key=value` options it takes, besides `name` and `prefix`.
    pub fn options(self) -> &'static [&'static str] {
        self.entry().2
    }

    /// The kind named `name` in a spec.
    pub fn from_name(name: &str) -> Option<Self> {
        KINDS.iter().find(|(_, known, _)| *known == name).map(|(kind, ..)| *kind)
    }

    /// The names of every kind, `, `-separated (for messages).
    pub fn names() -> String {
        KINDS.iter().map(|(_, name, _)| *name).collect::<Vec<_>>().join(", ")
    }
}

impl serde::Serialize for SourceKind {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        serializer.serialize_str(self.as_str())
    }
}

/// What to do with an episode whose input is bad.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OnError {
    /// Stop the build at the first problem (the default).
    #[default]
    Fail,
    /// Skip the episode, count it and list it in the manifest.
    Skip,
}

impl OnError {
    pub const CHOICES: [&str; 2] = ["fail", "skip"];

    pub fn as_str(self) -> &'static str {
        match self {
            OnError::Fail => "fail",
            OnError::Skip => "skip",
        }
    }

    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "fail" => Ok(OnError::Fail),
            "skip" => Ok(OnError::Skip),
            other => Err(FnavError::option("on_error", format!("takes `fail` or `skip`, not `{other}`"))),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SourceSpec {
    pub kind: SourceKind,
    pub path: PathBuf,
    /// A short label used in reports and the manifest (unique within a build).
    pub name: String,
    /// Prepended to every episode id of this source, to keep ids unique across sources.
    pub prefix: String,
    pub options: BTreeMap<String, String>,
}

impl SourceSpec {
    /// Parses `KIND:PATH[,key=value...]`, e.g.
    /// `vlnce:R2R/val_seen/val_seen.json.gz,frames=renders/val_seen,name=r2r`.
    pub fn parse(spec: &str) -> Result<Self> {
        let bad = |message: String| FnavError::input(InputProblem::BadSourceSpec, Location::file(spec), message);
        let (kind_text, rest) = spec.split_once(':').ok_or_else(|| {
            bad(format!("a source is KIND:PATH[,key=value...] with KIND one of {}", SourceKind::names()))
        })?;
        let kind = SourceKind::from_name(kind_text)
            .ok_or_else(|| bad(format!("unknown source kind `{kind_text}` ({})", SourceKind::names())))?;
        let mut parts = rest.split(',');
        let path = parts.next().unwrap_or_default();
        if path.is_empty() {
            return Err(bad("the source has no path".into()));
        }
        let mut options = BTreeMap::new();
        let mut name = None;
        let mut prefix = String::new();
        for part in parts {
            let (key, value) = part.split_once('=').ok_or_else(|| bad(format!("option `{part}` is not key=value")))?;
            match key {
                "name" => name = Some(value.to_string()),
                "prefix" => prefix = value.to_string(),
                k if kind.options().contains(&k) => {
                    options.insert(k.to_string(), value.to_string());
                }
                k => {
                    return Err(bad(format!(
                        "unknown option `{k}` for {} sources (takes: name, prefix{})",
                        kind.as_str(),
                        kind.options().iter().map(|o| format!(", {o}")).collect::<String>()
                    )))
                }
            }
        }
        let path = PathBuf::from(path);
        let name = name.unwrap_or_else(|| default_name(kind, &path));
        Ok(SourceSpec { kind, path, name, prefix, options })
    }

    pub fn option(&self, key: &str) -> Option<&str> {
        self.options.get(key).map(String::as_str)
    }
}

/// `val_seen` for `.../val_seen.json.gz`, `R2R` for a StreamVLN dataset folder.
fn default_name(kind: SourceKind, path: &std::path::Path) -> String {
    let file = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = file
        .trim_end_matches(".gz")
        .trim_end_matches(".jsonl")
        .trim_end_matches(".json")
        .trim_end_matches(".mcap")
        .to_string();
    if stem.is_empty() {
        kind.as_str().to_string()
    } else {
        stem
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_kind_path_and_options() {
        let spec = SourceSpec::parse("vlnce:a/val_seen.json.gz,frames=f,name=r2r,prefix=r2r/").unwrap();
        assert_eq!(spec.kind, SourceKind::Vlnce);
        assert_eq!(spec.path, PathBuf::from("a/val_seen.json.gz"));
        assert_eq!(spec.name, "r2r");
        assert_eq!(spec.prefix, "r2r/");
        assert_eq!(spec.option("frames"), Some("f"));
    }

    #[test]
    fn default_name_is_the_file_stem() {
        assert_eq!(SourceSpec::parse("chat:x/train.jsonl").unwrap().name, "train");
        assert_eq!(SourceSpec::parse("streamvln:data/R2R").unwrap().name, "R2R");
    }

    #[test]
    fn unknown_option_lists_the_valid_ones() {
        let err = SourceSpec::parse("chat:x.json,frames=y").unwrap_err().to_string();
        assert!(err.contains("unknown option `frames`"), "{err}");
        assert!(err.contains("images"), "{err}");
    }

    #[test]
    fn every_kind_parses_by_its_name_and_serialises_as_it() {
        for (kind, name, _) in KINDS {
            assert_eq!(SourceKind::from_name(name), Some(kind));
            assert_eq!(SourceSpec::parse(&format!("{name}:x")).unwrap().kind, kind);
            assert_eq!(serde_json::to_string(&kind).unwrap(), format!("\"{name}\""));
        }
        let err = SourceSpec::parse("rosbag:x").unwrap_err().to_string();
        assert!(err.contains("vlnce, streamvln, chat, ros2, lerobot"), "{err}");
    }

    #[test]
    fn unknown_kind_is_refused() {
        assert!(SourceSpec::parse("rosbag:x").is_err());
        assert!(SourceSpec::parse("no-colon").is_err());
    }
}
