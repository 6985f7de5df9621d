//! Which joints move together and at which exposure (部分アニメ), and per-key timing
//! overrides: the `--parts` TOML file ([`PartsFile`]), its resolution against one skeleton
//! ([`Parts`]), and the `--timing` JSON entries ([`TimingEntry`]).
//!
//! Pure: the files are read by `load`, everything else works on values.

/// What is wrong with a parts or timing file, or a timing entry: one sentence naming the
/// file (and the entry).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct PartsError(pub String);

type Result<T> = std::result::Result<T, PartsError>;

macro_rules! bail {
    ($($t:tt)*) => {
        return Err(PartsError(format!($($t)*)))
    };
}
use serde::{Deserialize, Serialize};

use crate::core::settings;
use crate::core::skeleton::Skeleton;

/// One part as configured: a name, joint-name patterns, an optional exposure.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PartSpec {
    /// The part's name (`head`, `arms`, …).
    pub name: String,
    /// Joint names or patterns (`*` = any run of characters), case-insensitive. A joint goes
    /// to the first part with a matching pattern.
    #[serde(default)]
    pub joints: Vec<String>,
    /// This part's exposure (2 = twos, 3 = threes); default the global `--on`.
    #[serde(default)]
    pub on: Option<u32>,
    /// Joints that no part matches go to the part marked `rest = true` (or the last part).
    #[serde(default)]
    pub rest: bool,
}

/// The `--parts` file.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PartsFile {
    pub part: Vec<PartSpec>,
}

/// The shipped parts files, by name: `--parts standard` (or `parts = "standard"`) is
/// config/parts.toml, embedded, so it works from any folder.
pub const SHIPPED_PARTS: &[(&str, &str)] = &[("standard", include_str!("../../config/parts.toml"))];

impl PartsFile {
    /// A shipped parts file by name ([`SHIPPED_PARTS`]), or a file.
    pub fn is_shipped(path: &std::path::Path) -> bool {
        !path.exists() && SHIPPED_PARTS.iter().any(|(n, _)| path.as_os_str() == *n)
    }

    /// Reads a parts file: a file of that name first, else a shipped one by name.
    pub fn load(path: &std::path::Path) -> Result<PartsFile> {
        let shipped = SHIPPED_PARTS
            .iter()
            .find(|(n, _)| path.as_os_str() == *n && !path.exists());
        let text = match shipped {
            Some((_, t)) => t.to_string(),
            None => std::fs::read_to_string(path).map_err(|e| {
                PartsError(format!(
                    "reading {} (a parts file, or a shipped one by name: {}): {e}",
                    path.display(),
                    SHIPPED_PARTS
                        .iter()
                        .map(|(n, _)| *n)
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })?,
        };
        let f: PartsFile =
            toml::from_str(&text).map_err(|e| PartsError(format!("{}: {e}", path.display())))?;
        if f.part.is_empty() {
            bail!("{}: no [[part]] tables", path.display());
        }
        for (i, p) in f.part.iter().enumerate() {
            if let Some(on) = p.on {
                if let Err(e) = settings::exposure(on as f64) {
                    bail!("{}: part[{i}].on: {e}", path.display());
                }
            }
        }
        Ok(f)
    }
}

/// Case-insensitive match with `*` wildcards.
pub fn name_matches(pattern: &str, name: &str) -> bool {
    let p: Vec<char> = pattern.to_lowercase().chars().collect();
    let n: Vec<char> = name.to_lowercase().chars().collect();
    let (mut pi, mut ni) = (0, 0);
    let (mut star, mut mark) = (None, 0);
    while ni < n.len() {
        if pi < p.len() && p[pi] != '*' && p[pi] == n[ni] {
            pi += 1;
            ni += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some(pi);
            mark = ni;
            pi += 1;
        } else if let Some(s) = star {
            pi = s + 1;
            mark += 1;
            ni = mark;
        } else {
            return false;
        }
    }
    while pi < p.len() && p[pi] == '*' {
        pi += 1;
    }
    pi == p.len()
}

/// Parts resolved against one skeleton.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Parts {
    pub names: Vec<String>,
    /// Part index of every joint (skeleton order).
    pub of_joint: Vec<usize>,
    /// Exposure per part.
    pub on: Vec<u32>,
}

impl Parts {
    /// One part, the whole body.
    pub fn whole(skeleton: &Skeleton, on: u32) -> Parts {
        Parts {
            names: vec!["body".into()],
            of_joint: vec![0; skeleton.joints.len()],
            on: vec![on],
        }
    }

    pub fn resolve(file: &PartsFile, skeleton: &Skeleton, default_on: u32) -> Parts {
        let rest = file
            .part
            .iter()
            .position(|p| p.rest)
            .unwrap_or(file.part.len() - 1);
        let of_joint = skeleton
            .joints
            .iter()
            .map(|j| {
                file.part
                    .iter()
                    .position(|p| p.joints.iter().any(|pat| name_matches(pat, &j.name)))
                    .unwrap_or(rest)
            })
            .collect();
        Parts {
            names: file.part.iter().map(|p| p.name.clone()).collect(),
            of_joint,
            on: file
                .part
                .iter()
                .map(|p| p.on.unwrap_or(default_on))
                .collect(),
        }
    }

    /// What a parts file does with a skeleton that its author may not expect, one sentence
    /// each: a part that gets no joint at all (its patterns match nothing here), and joints
    /// that match no part and go to the last part when no part is marked `rest = true`.
    pub fn problems(file: &PartsFile, skeleton: &Skeleton) -> Vec<String> {
        let parts = Parts::resolve(file, skeleton, 1);
        let mut out = Vec::new();
        let matched = |j: &crate::core::skeleton::Joint| {
            file.part
                .iter()
                .any(|p| p.joints.iter().any(|pat| name_matches(pat, &j.name)))
        };
        for (i, spec) in file.part.iter().enumerate() {
            if parts.of_joint.iter().all(|&p| p != i) {
                out.push(format!(
                    "part `{}` gets no joint: its patterns {:?} match no joint of this skeleton",
                    spec.name, spec.joints
                ));
            }
        }
        if !file.part.iter().any(|p| p.rest) {
            let fell: Vec<&str> = skeleton
                .joints
                .iter()
                .filter(|j| !matched(j))
                .map(|j| j.name.as_str())
                .collect();
            if !fell.is_empty() {
                let last = &file.part[file.part.len() - 1].name;
                const SHOWN: usize = 12;
                let more = fell.len().saturating_sub(SHOWN);
                out.push(format!(
                    "{} joint(s) match no part and go to the last part, `{last}` (mark a part `rest = true` to choose): {}{}",
                    fell.len(),
                    fell[..fell.len().min(SHOWN)].join(", "),
                    if more > 0 { format!(" and {more} more") } else { String::new() }
                ));
            }
        }
        out
    }

    pub fn len(&self) -> usize {
        self.names.len()
    }

    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Joints of part `p`, skeleton order.
    pub fn joints(&self, p: usize) -> Vec<usize> {
        (0..self.of_joint.len())
            .filter(|&j| self.of_joint[j] == p)
            .collect()
    }
}

/// Per-key timing overrides (`--timing FILE.json`): a list of `{"frame", "weight"}` and
/// `{"frame", "hold"}` entries, optionally with `"part"`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TimingEntry {
    /// Source frame (0-based).
    pub frame: usize,
    /// Spacing weight for the key at (or nearest, within one exposure) this frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight: Option<f64>,
    /// Forces a key at this frame, held at least this many grid frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hold: Option<u64>,
    /// Only for this part (name); default every part.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<String>,
}

impl TimingEntry {
    pub fn load(path: &std::path::Path) -> Result<Vec<TimingEntry>> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| PartsError(format!("reading {}: {e}", path.display())))?;
        let v: Vec<TimingEntry> = serde_json::from_str(&text)
            .map_err(|e| PartsError(format!("{}: {e}", path.display())))?;
        for (i, e) in v.iter().enumerate() {
            if let Some(w) = e.weight {
                if !(0.0..=1.0).contains(&w) {
                    bail!(
                        "{}: [{i}].weight: expected 0 to 1, found {w}",
                        path.display()
                    );
                }
            }
            if e.weight.is_none() && e.hold.is_none() {
                bail!("{}: [{i}]: needs \"weight\" or \"hold\"", path.display());
            }
        }
        Ok(v)
    }

    /// Every entry must match something: a part of `parts` (and a parts file at all, when
    /// it names one — `parts_file`), and a frame of a file of `frames` frames. An entry that
    /// matches nothing is an error naming it, not an override silently ignored.
    pub fn check_all(
        entries: &[TimingEntry],
        parts: &Parts,
        parts_file: bool,
        frames: usize,
    ) -> Result<()> {
        for (i, e) in entries.iter().enumerate() {
            let name = || {
                format!(
                    "timing entry [{i}] {}",
                    serde_json::to_string(e).unwrap_or_default()
                )
            };
            if e.frame >= frames {
                bail!(
                    "{}: frame {} is past the end (the file has {frames} frames, 0 to {})",
                    name(),
                    e.frame,
                    frames.saturating_sub(1)
                );
            }
            if let Some(part) = &e.part {
                if !parts_file {
                    bail!(
                        "{}: names part '{part}' but no parts file is given (--parts): the whole body is one part",
                        name()
                    );
                }
                if !parts.names.iter().any(|n| n == part) {
                    bail!(
                        "{}: no part named '{part}'; the parts are: {}",
                        name(),
                        parts.names.join(", ")
                    );
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A part whose patterns match nothing, and joints that fall to the last part unasked,
    /// are said (they were silently accepted); the shipped file on a CMU take says nothing.
    #[test]
    fn a_part_matching_nothing_and_joints_falling_through_are_said() {
        let m = crate::testing::cmu_take();
        let standard = PartsFile::load(std::path::Path::new("standard")).unwrap();
        assert_eq!(
            Parts::problems(&standard, &m.skeleton),
            Vec::<String>::new()
        );
        let file: PartsFile = toml::from_str(
            "[[part]]\nname = \"tail\"\njoints = [\"*tail*\"]\n\
             [[part]]\nname = \"arms\"\njoints = [\"*arm*\", \"*hand*\"]\n",
        )
        .unwrap();
        let said = Parts::problems(&file, &m.skeleton);
        assert_eq!(said.len(), 2, "{said:?}");
        assert!(said[0].starts_with("part `tail` gets no joint"), "{said:?}");
        assert!(said[1].contains("go to the last part, `arms`"), "{said:?}");
        assert!(said[1].contains("LeftKnee"), "{said:?}");
        // Marking a part `rest` is choosing: only the empty part is said.
        let file: PartsFile = toml::from_str(
            "[[part]]\nname = \"tail\"\njoints = [\"*tail*\"]\n\
             [[part]]\nname = \"body\"\njoints = [\"*arm*\"]\nrest = true\n",
        )
        .unwrap();
        assert_eq!(Parts::problems(&file, &m.skeleton).len(), 1);
    }

    #[test]
    fn patterns() {
        assert!(name_matches("*arm*", "LeftForeArm"));
        assert!(name_matches("lefthip", "LeftHip"));
        assert!(!name_matches("*hip", "Hips"));
        assert!(name_matches("*", ""));
        assert!(name_matches("a*b*c", "aXXbYc"));
        assert!(!name_matches("a*b*c", "aXXbY"));
    }
}
