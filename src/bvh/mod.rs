//! BVH (Biovision Hierarchy) reading and writing.
//!
//! Owns: the text format — HIERARCHY (ROOT/JOINT/End Site, OFFSET, CHANNELS in any order,
//! 3 or 6 or any subset per joint) and MOTION (`Frames:`, `Frame Time:`, one line of values
//! per frame). Tolerates what real exporters write: CRLF, LF or mixed line endings, tabs and
//! runs of blanks anywhere, trailing blanks, `.0083333`, scientific notation, `-0`, names
//! with colons or spaces, leaf joints without End Site, and a `Frames:` count that disagrees
//! with the lines present (the complete lines are used and a warning is kept).
//!
//! Invariants: no input panics; every error names the file, the 1-based line and what was
//! expected. Values are kept as f64 exactly as parsed; the writer prints the shortest text
//! that reads back to the same f64 unless asked for fewer decimals.
//!
//! [`retarget`]: a BVH skeleton's motion as Unity humanoid bones (for VMC receivers).

use std::fmt::Write as _;
use std::io::{self, Write};
use std::path::Path;

use glam::DVec3;
use thiserror::Error;

use crate::core::sampling::{values_at, FrameSource, SampleScratch};
use crate::core::skeleton::{Channel, Joint, Skeleton};
use crate::files;

pub mod retarget;

/// Joints one file may declare; far above any real rig, low enough to bound memory.
pub const MAX_JOINTS: usize = 4096;

/// Tabs of indentation the writer uses at most (deeper joints are indented as deep as this).
const MAX_INDENT: usize = 64;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum BvhError {
    /// The io error is part of the message and not also a `source`, so an error chain
    /// (`{:#}`) does not print it twice.
    #[error("{path}: {error}")]
    Io { path: String, error: io::Error },
    #[error("{file}:{line}: {message}")]
    Syntax {
        file: String,
        line: usize,
        message: String,
    },
}

/// A parsed BVH file: skeleton, frame time and every frame's channel values.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub skeleton: Skeleton,
    /// Seconds per frame.
    pub frame_time: f64,
    /// `frames × skeleton.channel_count()` values, frame-major.
    pub values: Vec<f64>,
    /// Non-fatal oddities (for example a `Frames:` count that disagrees with the lines).
    pub warnings: Vec<String>,
    /// The step the file's values are printed to (10^-decimals, the most decimals any value
    /// has; 1 for whole numbers); `None` when some value is in exponent notation or the
    /// motion was not read from text.
    pub precision: Option<f64>,
}

impl Motion {
    pub fn frames(&self) -> usize {
        self.values
            .len()
            .checked_div(self.skeleton.channel_count())
            .unwrap_or(0)
    }

    /// The values of frame `i`.
    pub fn frame(&self, i: usize) -> &[f64] {
        let n = self.skeleton.channel_count();
        &self.values[i * n..(i + 1) * n]
    }

    pub fn fps(&self) -> f64 {
        1.0 / self.frame_time
    }

    /// Channel values at source time `t` (seconds), as [`values_at`] samples them.
    pub fn values_at(&self, t: f64, out: &mut Vec<f64>) {
        let mut scratch = SampleScratch::default();
        values_at(self, &self.skeleton, self.frame_time, t, out, &mut scratch);
    }
}

impl FrameSource for Motion {
    fn available(&self) -> std::ops::Range<usize> {
        0..self.frames()
    }

    fn frame_into(&self, k: usize, out: &mut Vec<f64>) {
        out.clear();
        out.extend_from_slice(self.frame(k.min(self.frames().saturating_sub(1))));
    }
}

/// Reads and parses a BVH file: a regular file of at most [`files::MAX_INPUT_BYTES`], with at
/// least one frame (every command needs one; a skeleton alone is [`parse`]d).
pub fn read_file(path: impl AsRef<Path>) -> Result<Motion, BvhError> {
    let path = path.as_ref();
    let name = path.display().to_string();
    let bytes =
        files::read_bounded(path, files::MAX_INPUT_BYTES).map_err(|error| BvhError::Io {
            path: name.clone(),
            error,
        })?;
    let (m, header) = parse_counted(&bytes, &name, MAX_JOINTS)?;
    if m.frames() == 0 {
        return Err(syntax(
            &name,
            header.line,
            format!("no frames (Frames: {} and no frame lines)", header.frames),
        ));
    }
    Ok(m)
}

/// Parses BVH bytes; `file` names the source in errors.
pub fn parse_bytes(bytes: &[u8], file: &str) -> Result<Motion, BvhError> {
    parse_counted(bytes, file, MAX_JOINTS).map(|(m, _)| m)
}

/// The `Frames:` line of a file: where it is, and the count it says.
struct FramesLine {
    line: usize,
    frames: usize,
}

/// [`parse_bytes`], and its `Frames:` line.
fn parse_counted(
    bytes: &[u8],
    file: &str,
    max_joints: usize,
) -> Result<(Motion, FramesLine), BvhError> {
    // Strict validation is much faster than the lossy walk; garbage takes the slow path and
    // then fails with a syntax error naming its line.
    match std::str::from_utf8(bytes) {
        Ok(text) => parse_text(text, file, max_joints),
        Err(_) => parse_text(&String::from_utf8_lossy(bytes), file, max_joints),
    }
}

/// Parses BVH text; `file` names the source in errors.
pub fn parse(text: &str, file: &str) -> Result<Motion, BvhError> {
    parse_limited(text, file, MAX_JOINTS)
}

/// [`parse`] refusing a skeleton of more than `max_joints` joints as soon as it gets there
/// (a network peer's skeleton is parsed against the daemon's limit, not the file format's).
pub fn parse_limited(text: &str, file: &str, max_joints: usize) -> Result<Motion, BvhError> {
    parse_text(text, file, max_joints).map(|(m, _)| m)
}

/// The parse, and its `Frames:` line (where a file without frames is said to be).
fn parse_text(text: &str, file: &str, max_joints: usize) -> Result<(Motion, FramesLine), BvhError> {
    let mut p = Parser {
        file,
        max_joints: max_joints.min(MAX_JOINTS),
        lines: text.split('\n'),
        line_no: 0,
        pending: Vec::new(),
        pos: 0,
        token_line: 1,
    };
    p.expect_keyword("HIERARCHY")?;
    let mut skeleton = Skeleton::default();
    let (line, tok) = p.token("'ROOT'")?;
    if !tok.eq_ignore_ascii_case("ROOT") {
        return Err(p.err_at(line, format!("expected 'ROOT', found '{}'", tok)));
    }
    p.joint(&mut skeleton, None)?;
    // Some exporters write further ROOTs; we keep one skeleton per file.
    let (line, tok) = p.token("'MOTION'")?;
    if tok.eq_ignore_ascii_case("ROOT") {
        return Err(p.err_at(
            line,
            "a second ROOT is not supported (one skeleton per file)",
        ));
    }
    if !tok.eq_ignore_ascii_case("MOTION") {
        return Err(p.err_at(line, format!("expected 'MOTION' or '}}', found '{}'", tok)));
    }
    let header_frames = p.labelled_number("Frames:")?;
    let frames_line = p.line_no;
    if header_frames < 0.0 || header_frames.fract() != 0.0 || header_frames > 1e12 {
        return Err(p.err(format!(
            "expected a whole number of frames after 'Frames:', found {header_frames}"
        )));
    }
    let header_frames = header_frames as usize;
    let frame_time = p.frame_time()?;
    if !p.rest_is_empty() {
        return Err(p.err("unexpected text after the frame time"));
    }

    let n = skeleton.channel_count();
    let mut values = Vec::with_capacity(header_frames.saturating_mul(n).min(text.len() / 2));
    let mut present = 0usize;
    let mut truncated = None;
    let (mut decimals, mut exponent) = (0usize, false);
    while let Some(line) = p.lines.next() {
        p.line_no += 1;
        let start = values.len();
        for tok in line.split_ascii_whitespace() {
            // The printed precision, in the same pass: decimals after the dot, or an exponent.
            for (i, &c) in tok.as_bytes().iter().enumerate() {
                match c {
                    b'.' => decimals = decimals.max(tok.len() - i - 1),
                    b'e' | b'E' => exponent = true,
                    _ => {}
                }
            }
            if values.len() - start == n {
                // One value past the channel count is enough to tell: a hostile 400 MB line
                // is not read on into gigabytes of values.
                return Err(syntax(
                    file,
                    p.line_no,
                    format!("frame {present} has more than {n} values (one per channel)"),
                ));
            }
            match tok.parse::<f64>() {
                Ok(v) if v.is_finite() => values.push(v),
                Ok(_) => {
                    return Err(syntax(
                        file,
                        p.line_no,
                        format!("non-finite value '{tok}' in frame {}", present),
                    ))
                }
                Err(_) => {
                    return Err(syntax(
                        file,
                        p.line_no,
                        format!(
                            "expected a number in frame {}, found '{}'",
                            present,
                            clip(tok)
                        ),
                    ))
                }
            }
        }
        let got = values.len() - start;
        if got == 0 {
            continue;
        }
        if got < n && p.lines.clone().all(|l| l.trim().is_empty()) {
            // A last line cut mid-way (a recording killed mid-write, a copy cut short) is
            // treated like a wrong `Frames:` count: warned about, and the complete frames used.
            values.truncate(start);
            truncated = Some((p.line_no, got));
            break;
        }
        if got != n {
            return Err(syntax(
                file,
                p.line_no,
                format!(
                    "frame {} has {got} values, expected {n} (one per channel)",
                    present
                ),
            ));
        }
        present += 1;
    }
    let mut warnings = Vec::new();
    if let Some((line, got)) = truncated {
        warnings.push(format!(
            "{file}:{line}: the last frame line is cut short ({got} of {n} values); using the {present} complete frame{}",
            if present == 1 { "" } else { "s" }
        ));
    }
    // A cut last line that the header counted is said once, above.
    if present != header_frames && !(truncated.is_some() && header_frames == present + 1) {
        warnings.push(format!(
            "{file}: header says Frames: {header_frames} but {present} complete frame lines are present; using {present}"
        ));
    }
    let m = Motion {
        skeleton,
        frame_time,
        values,
        warnings,
        precision: (!exponent).then(|| 10f64.powi(-(decimals as i32))),
    };
    Ok((
        m,
        FramesLine {
            line: frames_line,
            frames: header_frames,
        },
    ))
}

fn syntax(file: &str, line: usize, message: impl Into<String>) -> BvhError {
    BvhError::Syntax {
        file: file.to_string(),
        line,
        message: message.into(),
    }
}

/// Shortens a token for an error message (binary garbage can be long).
fn clip(s: &str) -> String {
    let mut out: String = s.chars().take(32).collect();
    if out.len() < s.len() {
        out.push('…');
    }
    out
}

struct Parser<'a, I: Iterator<Item = &'a str>> {
    file: &'a str,
    lines: I,
    line_no: usize,
    pending: Vec<&'a str>,
    pos: usize,
    /// The last line that held a token: where "unexpected end of file" points.
    token_line: usize,
    /// Joints accepted, at most.
    max_joints: usize,
}

impl<'a, I: Iterator<Item = &'a str>> Parser<'a, I> {
    fn err(&self, message: impl Into<String>) -> BvhError {
        syntax(self.file, self.line_no.max(1), message)
    }
    fn err_at(&self, line: usize, message: impl Into<String>) -> BvhError {
        syntax(self.file, line.max(1), message)
    }

    /// Loads the next line that has a token; false at end of input.
    fn fill(&mut self) -> bool {
        while self.pos >= self.pending.len() {
            match self.lines.next() {
                Some(l) => {
                    self.line_no += 1;
                    self.pending = l.split_ascii_whitespace().collect();
                    self.pos = 0;
                    if !self.pending.is_empty() {
                        self.token_line = self.line_no;
                    }
                }
                None => return false,
            }
        }
        true
    }

    fn token(&mut self, expected: &str) -> Result<(usize, &'a str), BvhError> {
        if !self.fill() {
            return Err(self.err_at(
                self.token_line,
                format!("unexpected end of file, expected {expected}"),
            ));
        }
        let t = self.pending[self.pos];
        self.pos += 1;
        Ok((self.line_no, t))
    }

    fn rest_is_empty(&self) -> bool {
        self.pos >= self.pending.len()
    }

    /// The remaining tokens of the current line, joined by one blank (joint names).
    fn rest_of_line(&mut self) -> Vec<&'a str> {
        let rest = self.pending[self.pos..].to_vec();
        self.pos = self.pending.len();
        rest
    }

    fn expect_keyword(&mut self, kw: &str) -> Result<(), BvhError> {
        let (line, t) = self.token(&format!("'{kw}'"))?;
        // A UTF-8 byte-order mark may precede the first keyword.
        let t = t.trim_start_matches('\u{feff}');
        if t.eq_ignore_ascii_case(kw) {
            Ok(())
        } else {
            Err(self.err_at(line, format!("expected '{kw}', found '{}'", clip(t))))
        }
    }

    fn number(&mut self, what: &str) -> Result<f64, BvhError> {
        let (line, t) = self.token(what)?;
        parse_number(t)
            .ok_or_else(|| self.err_at(line, format!("expected {what}, found '{}'", clip(t))))
    }

    fn offset(&mut self, owner: &str) -> Result<DVec3, BvhError> {
        let (line, t) = self.token("'OFFSET'")?;
        if !t.eq_ignore_ascii_case("OFFSET") {
            return Err(self.err_at(
                line,
                format!("expected 'OFFSET' in {owner}, found '{}'", clip(t)),
            ));
        }
        let x = self.number("the OFFSET x value")?;
        let y = self.number("the OFFSET y value")?;
        let z = self.number("the OFFSET z value")?;
        Ok(DVec3::new(x, y, z))
    }

    /// `Frames: N` — the label may be glued to the number (`Frames:12`).
    fn labelled_number(&mut self, label: &str) -> Result<f64, BvhError> {
        let (line, t) = self.labelled_token(label)?;
        parse_number(t).ok_or_else(|| {
            self.err_at(
                line,
                format!("expected a number after '{label}', found '{}'", clip(t)),
            )
        })
    }

    /// The text after `label`, glued to it or the next token, and its line.
    fn labelled_token(&mut self, label: &str) -> Result<(usize, &'a str), BvhError> {
        let (line, t) = self.token(&format!("'{label}'"))?;
        let lower = t.to_ascii_lowercase();
        let want = label.to_ascii_lowercase();
        if let Some(rest) = lower.strip_prefix(&want) {
            if !rest.is_empty() {
                return Ok((line, &t[label.len()..]));
            }
            return self.token(&format!("a number after '{label}'"));
        }
        Err(self.err_at(line, format!("expected '{label}', found '{}'", clip(t))))
    }

    fn frame_time(&mut self) -> Result<f64, BvhError> {
        let (line, t) = self.token("'Frame Time:'")?;
        if !t.eq_ignore_ascii_case("Frame") {
            return Err(self.err_at(line, format!("expected 'Frame Time:', found '{}'", clip(t))));
        }
        let (line, text) = self.labelled_token("Time:")?;
        let range = crate::core::settings::FRAME_TIME_RANGE_S;
        match text.parse::<f64>() {
            // Grids and histories are sized from it: 1e6 s or 1e-300 s would be memory bombs.
            Ok(v) if range.contains(&v) => Ok(v),
            Ok(_) => Err(self.err_at(
                line,
                format!(
                    "Frame Time {} s is outside {}–{} s",
                    clip(text),
                    range.start(),
                    range.end()
                ),
            )),
            Err(_) => Err(self.err_at(
                line,
                format!("expected a number after 'Time:', found '{}'", clip(text)),
            )),
        }
    }

    /// Parses a joint after its ROOT/JOINT keyword, with its children: iteratively, so the
    /// deepest chain the format allows needs no deeper stack than a flat one (a hostile
    /// skeleton message is parsed on a 2 MiB worker thread).
    fn joint(&mut self, sk: &mut Skeleton, parent: Option<usize>) -> Result<(), BvhError> {
        let first = self.joint_head(sk, parent)?;
        // Open joints, innermost last: each one's index and a token already read.
        let mut open: Vec<(usize, Option<(usize, &'a str)>)> = vec![first];
        while let Some(top) = open.last_mut() {
            let index = top.0;
            let (l, t) = match top.1.take() {
                Some(x) => x,
                None => self.token("'JOINT', 'End Site' or '}'")?,
            };
            if t == "}" {
                open.pop();
            } else if t.eq_ignore_ascii_case("JOINT") {
                let child = self.joint_head(sk, Some(index))?;
                open.push(child);
            } else if t.eq_ignore_ascii_case("End") {
                let (l2, site) = self.token("'Site'")?;
                if !site.eq_ignore_ascii_case("Site") {
                    return Err(self.err_at(
                        l2,
                        format!("expected 'Site' after 'End', found '{}'", clip(site)),
                    ));
                }
                let (l3, b) = self.token("'{'")?;
                if b != "{" {
                    return Err(self.err_at(
                        l3,
                        format!("expected '{{' after End Site, found '{}'", clip(b)),
                    ));
                }
                let o = self.offset("End Site")?;
                let (l4, c) = self.token("'}'")?;
                if c != "}" {
                    return Err(self.err_at(
                        l4,
                        format!("expected '}}' to close End Site, found '{}'", clip(c)),
                    ));
                }
                sk.joints[index].end_site = Some(o);
            } else if t.eq_ignore_ascii_case("MOTION") {
                return Err(self.err_at(
                    l,
                    format!(
                        "expected '}}' to close joint '{}' before MOTION",
                        sk.joints[index].name
                    ),
                ));
            } else {
                return Err(self.err_at(
                    l,
                    format!("expected 'JOINT', 'End Site' or '}}', found '{}'", clip(t)),
                ));
            }
        }
        Ok(())
    }

    /// A joint's name, brace, offset and channels (pushed onto `sk`): its index, and the
    /// token after them if it was read already.
    #[allow(clippy::type_complexity)]
    fn joint_head(
        &mut self,
        sk: &mut Skeleton,
        parent: Option<usize>,
    ) -> Result<(usize, Option<(usize, &'a str)>), BvhError> {
        let line = self.line_no;
        let mut parts = self.rest_of_line();
        let mut brace_on_line = false;
        if parts.last() == Some(&"{") {
            parts.pop();
            brace_on_line = true;
        }
        if parts.is_empty() {
            return Err(self.err_at(line, "expected a joint name after ROOT/JOINT"));
        }
        let name = parts.join(" ");
        if !brace_on_line {
            let (l, t) = self.token("'{'")?;
            if t != "{" {
                return Err(self.err_at(
                    l,
                    format!("expected '{{' after JOINT name, found '{}'", clip(t)),
                ));
            }
        }
        if sk.joints.len() >= self.max_joints {
            return Err(self.err_at(line, format!("more than {} joints", self.max_joints)));
        }
        let offset = self.offset(&name)?;
        let (l, t) = self.token("'CHANNELS'")?;
        let mut channels = Vec::new();
        let mut next = None;
        if t.eq_ignore_ascii_case("CHANNELS") {
            let count = self.number("the channel count")?;
            if !(0.0..=6.0).contains(&count) || count.fract() != 0.0 {
                return Err(self.err_at(
                    self.line_no,
                    format!("expected a channel count from 0 to 6, found {count}"),
                ));
            }
            for _ in 0..count as usize {
                let (l, c) = self.token("a channel name")?;
                let ch = Channel::parse(c).ok_or_else(|| {
                    self.err_at(
                        l,
                        format!(
                            "expected a channel name (Xposition … Zrotation), found '{}'",
                            clip(c)
                        ),
                    )
                })?;
                channels.push(ch);
            }
        } else {
            // A joint with no CHANNELS line: legal in a few exporters' output.
            next = Some((l, t));
        }
        // The channel count so far, without summing every joint again (linear parse).
        let first_channel = sk
            .joints
            .last()
            .map_or(0, |j| j.first_channel + j.channels.len());
        let index = sk.joints.len();
        sk.joints.push(Joint {
            name,
            parent,
            offset,
            channels,
            first_channel,
            end_site: None,
        });
        Ok((index, next))
    }
}

fn parse_number(t: &str) -> Option<f64> {
    t.parse::<f64>().ok().filter(|v| v.is_finite())
}

/// How the writer prints values.
#[derive(Debug, Clone, Copy, Default)]
pub struct WriteOptions {
    /// Decimals per value; `None` prints the shortest text that reads back exactly.
    pub decimals: Option<usize>,
}

/// Writes the HIERARCHY section and the MOTION header for `frames` frames.
pub fn write_header(
    out: &mut impl Write,
    skeleton: &Skeleton,
    frames: usize,
    frame_time: f64,
) -> io::Result<()> {
    if skeleton.has_quat() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "quaternion channels cannot be written to BVH: write Skeleton::bvh_layout()",
        ));
    }
    let mut s = String::from("HIERARCHY\n");
    // Children in file order, found once (linear), and the joints written depth first with
    // an explicit stack (the deepest chain the format allows needs no deep call stack).
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); skeleton.joints.len()];
    for (k, j) in skeleton.joints.iter().enumerate() {
        if let Some(p) = j.parent.filter(|&p| p < k) {
            children[p].push(k);
        }
    }
    // (joint, depth, opening or closing)
    let mut todo: Vec<(usize, usize, bool)> = Vec::new();
    for (i, j) in skeleton.joints.iter().enumerate().rev() {
        if j.parent.is_none() {
            todo.push((i, 0, true));
        }
    }
    while let Some((i, depth, opening)) = todo.pop() {
        // Indentation is capped: a pathological chain does not make the header quadratic.
        let ind = "\t".repeat(depth.min(MAX_INDENT));
        let j = &skeleton.joints[i];
        if opening {
            let kw = if j.parent.is_none() { "ROOT" } else { "JOINT" };
            let _ = writeln!(s, "{ind}{kw} {}", j.name);
            let _ = writeln!(s, "{ind}{{");
            let _ = writeln!(
                s,
                "{ind}\tOFFSET {} {} {}",
                j.offset.x, j.offset.y, j.offset.z
            );
            if !j.channels.is_empty() {
                let names: Vec<&str> = j.channels.iter().map(|c| c.name()).collect();
                let _ = writeln!(s, "{ind}\tCHANNELS {} {}", names.len(), names.join(" "));
            }
            todo.push((i, depth, false));
            for &c in children[i].iter().rev() {
                todo.push((c, depth + 1, true));
            }
        } else {
            if let Some(e) = j.end_site {
                let _ = writeln!(
                    s,
                    "{ind}\tEnd Site\n{ind}\t{{\n{ind}\t\tOFFSET {} {} {}\n{ind}\t}}",
                    e.x, e.y, e.z
                );
            }
            let _ = writeln!(s, "{ind}}}");
        }
    }
    let _ = write!(s, "MOTION\nFrames: {frames}\nFrame Time: {frame_time}\n");
    out.write_all(s.as_bytes())
}

/// Appends one frame line to `line` (cleared first).
pub fn format_frame(line: &mut String, values: &[f64], opts: WriteOptions) {
    line.clear();
    for (k, v) in values.iter().enumerate() {
        if k > 0 {
            line.push(' ');
        }
        match opts.decimals {
            None => {
                let _ = write!(line, "{v}");
            }
            Some(d) => {
                let start = line.len();
                let _ = write!(line, "{v:.d$}");
                // Trim trailing zeros so files stay small, and "-0" to "0".
                if line[start..].contains('.') {
                    while line.ends_with('0') {
                        line.pop();
                    }
                    if line.ends_with('.') {
                        line.pop();
                    }
                }
                if &line[start..] == "-0" {
                    line.replace_range(start.., "0");
                }
            }
        }
    }
    line.push('\n');
}

/// Writes a whole motion as BVH.
pub fn write(out: &mut impl Write, motion: &Motion, opts: WriteOptions) -> io::Result<()> {
    let frames = motion.frames();
    write_header(out, &motion.skeleton, frames, motion.frame_time)?;
    let mut line = String::new();
    for i in 0..frames {
        format_frame(&mut line, motion.frame(i), opts);
        out.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// Writes a motion to a file as [`files::write_with`] does: through a temporary renamed into
/// place, so a reader never sees half a file (a device or FIFO is written in place).
pub fn write_file(
    path: impl AsRef<Path>,
    motion: &Motion,
    opts: WriteOptions,
) -> Result<(), BvhError> {
    let path = path.as_ref();
    files::write_with(path, false, |mut w| write(&mut w, motion, opts)).map_err(|error| {
        BvhError::Io {
            path: path.display().to_string(),
            error,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMALL: &str = "HIERARCHY\r\nROOT Hips\r\n{\r\n\tOFFSET 0 0 0\r\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation \r\n\tJOINT mixamorig:Spine\n{\n  OFFSET 0 1.5e1 -0\n  CHANNELS 3 Xrotation Yrotation Zrotation\n  End Site\n  {\n OFFSET 0 5 0\n  }\n }\n}\nMOTION\nFrames:\t2\nFrame Time: .0083333\n1 2 3 4 5 6 7 8 9 \r\n-0 0 0 0 0 0 1e-3 2 3\n";

    #[test]
    fn parses_quirks() {
        let m = parse(SMALL, "small.bvh").unwrap();
        assert_eq!(m.skeleton.joints.len(), 2);
        assert_eq!(m.skeleton.joints[1].name, "mixamorig:Spine");
        assert_eq!(m.skeleton.joints[1].offset, DVec3::new(0.0, 15.0, 0.0));
        assert_eq!(
            m.skeleton.joints[1].end_site,
            Some(DVec3::new(0.0, 5.0, 0.0))
        );
        assert_eq!(m.frames(), 2);
        assert_eq!(m.frame_time, 0.0083333);
        assert_eq!(m.frame(1)[6], 1e-3);
        assert!(m.warnings.is_empty());
    }

    #[test]
    fn round_trips() {
        let m = parse(SMALL, "small.bvh").unwrap();
        let mut buf = Vec::new();
        write(&mut buf, &m, WriteOptions::default()).unwrap();
        let back = parse_bytes(&buf, "back.bvh").unwrap();
        assert_eq!(back.skeleton, m.skeleton);
        assert_eq!(back.values, m.values);
    }

    #[test]
    fn frame_count_mismatch_warns() {
        let s = SMALL.replace("Frames:\t2", "Frames: 5");
        let m = parse(&s, "x.bvh").unwrap();
        assert_eq!(m.frames(), 2);
        assert_eq!(m.warnings.len(), 1);
    }

    #[test]
    fn errors_name_the_line() {
        let s = SMALL.replace("mixamorig:Spine\n{", "mixamorig:Spine\nOFFSET");
        let e = parse(&s, "take.bvh").unwrap_err().to_string();
        assert_eq!(
            e,
            "take.bvh:7: expected '{' after JOINT name, found 'OFFSET'"
        );
    }

    #[test]
    fn decimals_trim() {
        let mut l = String::new();
        format_frame(
            &mut l,
            &[1.5, -0.0000001, 2.0, 1.23456789],
            WriteOptions { decimals: Some(6) },
        );
        assert_eq!(l, "1.5 0 2 1.234568\n");
    }
}
