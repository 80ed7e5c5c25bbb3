//! BVH files: the hierarchy (ROOT / JOINT / End Site, any channel count and
//! rotation order) and the MOTION frames. The reader accepts CRLF or LF and
//! tabs or spaces and reports the line of anything it cannot read; the writer
//! prints six decimals, as the GENEA 2022 data does, with LF line ends.

use std::fmt::Write as _;
use std::io::Write;
use std::path::Path;

use glam::{DQuat, DVec3};

use super::skeleton::{Channel, Joint, Skeleton};
use crate::error::{FileError, SyntaxError, create_file, read_text};

/// Decimals written for offsets and channel values.
const PRINTED_DECIMALS: usize = 6;

/// A skeleton and its animation: `frame_count` frames of `channel_count`
/// values each (centimetres and degrees, as in the file).
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub skeleton: Skeleton,
    pub frame_time: f64,
    values: Vec<f64>,
}

impl Motion {
    /// Wraps frame values laid out frame after frame in MOTION column order.
    pub fn new(skeleton: Skeleton, frame_time: f64, values: Vec<f64>) -> Self {
        let width = skeleton.channel_count();
        assert!(
            width == 0 && values.is_empty() || width > 0 && values.len().is_multiple_of(width),
            "motion values are not whole frames"
        );
        Self {
            skeleton,
            frame_time,
            values,
        }
    }

    pub fn frame_count(&self) -> usize {
        match self.skeleton.channel_count() {
            0 => 0,
            width => self.values.len() / width,
        }
    }

    pub fn frame(&self, index: usize) -> &[f64] {
        let width = self.skeleton.channel_count();
        &self.values[index * width..(index + 1) * width]
    }

    pub fn fps(&self) -> f64 {
        1.0 / self.frame_time
    }

    pub fn duration_seconds(&self) -> f64 {
        self.frame_count() as f64 * self.frame_time
    }

    pub fn read(path: &Path) -> Result<Motion, FileError> {
        parse(&read_text(path)?).map_err(|e| FileError::syntax(path, e))
    }

    pub fn write(&self, path: &Path) -> Result<(), FileError> {
        let mut out = create_file(path)?;
        out.write_all(self.to_bvh_string().as_bytes())
            .and_then(|()| out.flush())
            .map_err(|e| FileError::io(path, e))
    }

    pub fn to_bvh_string(&self) -> String {
        let mut text = String::from("HIERARCHY\n");
        let children = children_of(&self.skeleton);
        write_joint(&mut text, &self.skeleton, &children, 0, 0);
        let _ = writeln!(
            text,
            "MOTION\nFrames: {}\nFrame Time: {}",
            self.frame_count(),
            self.frame_time
        );
        for index in 0..self.frame_count() {
            for (column, value) in self.frame(index).iter().enumerate() {
                let separator = if column == 0 { "" } else { " " };
                let _ = write!(text, "{separator}{value:.PRINTED_DECIMALS$}");
            }
            text.push('\n');
        }
        text
    }
}

fn children_of(skeleton: &Skeleton) -> Vec<Vec<usize>> {
    let mut children = vec![Vec::new(); skeleton.joints().len()];
    for (index, joint) in skeleton.joints().iter().enumerate() {
        if let Some(parent) = joint.parent {
            children[parent].push(index);
        }
    }
    children
}

fn write_joint(
    text: &mut String,
    skeleton: &Skeleton,
    children: &[Vec<usize>],
    index: usize,
    depth: usize,
) {
    let joint = &skeleton.joints()[index];
    let indent = "\t".repeat(depth);
    let keyword = if depth == 0 { "ROOT" } else { "JOINT" };
    let _ = writeln!(text, "{indent}{keyword} {}\n{indent}{{", joint.name);
    let _ = writeln!(text, "{indent}\tOFFSET {}", format_vector(joint.offset));
    let names: Vec<String> = joint.channels.iter().map(|c| c.name()).collect();
    let _ = writeln!(
        text,
        "{indent}\tCHANNELS {} {}",
        names.len(),
        names.join(" ")
    );
    for &child in &children[index] {
        write_joint(text, skeleton, children, child, depth + 1);
    }
    if let Some(end) = joint.end_site {
        let _ = writeln!(
            text,
            "{indent}\tEnd Site\n{indent}\t{{\n{indent}\t\tOFFSET {}\n{indent}\t}}",
            format_vector(end)
        );
    }
    let _ = writeln!(text, "{indent}}}");
}

fn format_vector(v: DVec3) -> String {
    format!("{:.p$} {:.p$} {:.p$}", v.x, v.y, v.z, p = PRINTED_DECIMALS)
}

/// Parses a whole BVH file.
pub fn parse(text: &str) -> Result<Motion, SyntaxError> {
    let lines: Vec<&str> = text.lines().collect();
    let motion_line = lines
        .iter()
        .position(|l| l.trim() == "MOTION")
        .ok_or_else(|| {
            SyntaxError::new(
                lines.len().max(1),
                "no MOTION section (is the file truncated?)",
            )
        })?;
    let skeleton = HierarchyParser::new(&lines[..motion_line]).parse()?;
    let frames = parse_frames(&lines, motion_line, skeleton.channel_count())?;
    Ok(Motion::new(skeleton, frames.frame_time, frames.values))
}

/// Tokens of the hierarchy section, each with its 1-based line number.
struct HierarchyParser<'a> {
    tokens: Vec<(usize, &'a str)>,
    next: usize,
    joints: Vec<Joint>,
    end_line: usize,
}

impl<'a> HierarchyParser<'a> {
    fn new(lines: &[&'a str]) -> Self {
        let tokens = lines
            .iter()
            .enumerate()
            .flat_map(|(i, line)| line.split_whitespace().map(move |t| (i + 1, t)))
            .collect();
        Self {
            tokens,
            next: 0,
            joints: Vec::new(),
            end_line: lines.len().max(1),
        }
    }

    fn parse(mut self) -> Result<Skeleton, SyntaxError> {
        self.expect("HIERARCHY")?;
        self.expect("ROOT")?;
        self.parse_joint(None)?;
        if let Some((line, token)) = self.peek() {
            return Err(SyntaxError::new(
                line,
                format!("unexpected '{token}' after the root joint (only one ROOT is supported)"),
            ));
        }
        let end_line = self.end_line;
        Skeleton::new(self.joints).map_err(|message| SyntaxError::new(end_line, message))
    }

    fn peek(&self) -> Option<(usize, &'a str)> {
        self.tokens.get(self.next).copied()
    }

    fn take(&mut self, wanted: &str) -> Result<(usize, &'a str), SyntaxError> {
        let token = self.peek().ok_or_else(|| {
            SyntaxError::new(
                self.end_line,
                format!("the hierarchy ends where {wanted} was expected (missing '}}'?)"),
            )
        })?;
        self.next += 1;
        Ok(token)
    }

    fn expect(&mut self, keyword: &str) -> Result<usize, SyntaxError> {
        let (line, token) = self.take(&format!("'{keyword}'"))?;
        if token != keyword {
            return Err(SyntaxError::new(
                line,
                format!("expected '{keyword}', found '{token}'"),
            ));
        }
        Ok(line)
    }

    fn number(&mut self, what: &str) -> Result<f64, SyntaxError> {
        let (line, token) = self.take(what)?;
        parse_finite(token)
            .ok_or_else(|| SyntaxError::new(line, format!("{what}: '{token}' is not a number")))
    }

    fn vector(&mut self, what: &str) -> Result<DVec3, SyntaxError> {
        Ok(DVec3::new(
            self.number(what)?,
            self.number(what)?,
            self.number(what)?,
        ))
    }

    /// The joint name: every token left on the keyword's line.
    fn joint_name(&mut self, keyword_line: usize) -> Result<String, SyntaxError> {
        let mut parts = Vec::new();
        while let Some((_, token)) = self.peek().filter(|(line, _)| *line == keyword_line) {
            parts.push(token);
            self.next += 1;
        }
        if parts.is_empty() {
            return Err(SyntaxError::new(keyword_line, "a joint without a name"));
        }
        Ok(parts.join(" "))
    }

    fn parse_joint(&mut self, parent: Option<usize>) -> Result<(), SyntaxError> {
        let keyword_line = self.tokens[self.next - 1].0;
        let name = self.joint_name(keyword_line)?;
        let open_line = self.expect("{")?;
        let index = self.joints.len();
        self.joints.push(Joint {
            name: name.clone(),
            parent,
            offset: DVec3::ZERO,
            channels: Vec::new(),
            end_site: None,
            rest_rotation: DQuat::IDENTITY,
        });
        let mut has_offset = false;
        loop {
            let wanted = format!("'}}' closing joint '{name}' (opened on line {open_line})");
            let (line, token) = self.take(&wanted)?;
            match token {
                "OFFSET" => {
                    self.joints[index].offset =
                        self.vector(&format!("OFFSET of joint '{name}'"))?;
                    has_offset = true;
                }
                "CHANNELS" => self.joints[index].channels = self.channels(&name)?,
                "JOINT" => self.parse_joint(Some(index))?,
                "End" => self.joints[index].end_site = Some(self.end_site(&name)?),
                "}" if has_offset => return Ok(()),
                "}" => {
                    return Err(SyntaxError::new(
                        line,
                        format!("joint '{name}' has no OFFSET"),
                    ));
                }
                other => {
                    return Err(SyntaxError::new(
                        line,
                        format!("unexpected '{other}' in joint '{name}'"),
                    ));
                }
            }
        }
    }

    fn channels(&mut self, joint: &str) -> Result<Vec<Channel>, SyntaxError> {
        let (line, count) = self.take("the channel count")?;
        let count: usize = count.parse().map_err(|_| {
            SyntaxError::new(
                line,
                format!("joint '{joint}': channel count '{count}' is not a whole number"),
            )
        })?;
        let mut channels = Vec::with_capacity(count);
        for found in 0..count {
            let (line, token) = self.take("a channel name")?;
            let channel = Channel::parse(token).ok_or_else(|| {
                SyntaxError::new(
                    line,
                    format!("joint '{joint}' declares {count} channels but lists {found}: '{token}' is not a channel name"),
                )
            })?;
            channels.push(channel);
        }
        if let Some((line, token)) = self.peek().filter(|(_, t)| Channel::parse(t).is_some()) {
            return Err(SyntaxError::new(
                line,
                format!("joint '{joint}' declares {count} channels but lists more ('{token}')"),
            ));
        }
        Ok(channels)
    }

    fn end_site(&mut self, joint: &str) -> Result<DVec3, SyntaxError> {
        self.expect("Site")?;
        self.expect("{")?;
        self.expect("OFFSET")?;
        let offset = self.vector(&format!("End Site OFFSET of joint '{joint}'"))?;
        self.expect("}")?;
        Ok(offset)
    }
}

struct Frames {
    frame_time: f64,
    values: Vec<f64>,
}

fn parse_frames(lines: &[&str], motion_line: usize, width: usize) -> Result<Frames, SyntaxError> {
    let mut rest = lines
        .iter()
        .enumerate()
        .skip(motion_line + 1)
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let last_line = lines.len();
    let (line, text) = rest
        .next()
        .ok_or_else(|| SyntaxError::new(last_line, "missing 'Frames:' after MOTION"))?;
    let declared = header_value(line, text, "Frames:")?
        .parse::<usize>()
        .map_err(|_| SyntaxError::new(line, "'Frames:' is not a whole number"))?;
    let (line, text) = rest
        .next()
        .ok_or_else(|| SyntaxError::new(last_line, "missing 'Frame Time:'"))?;
    let frame_time = header_value(line, text, "Frame Time:")?;
    let frame_time = parse_finite(frame_time)
        .filter(|t| *t > 0.0)
        .ok_or_else(|| {
            SyntaxError::new(
                line,
                format!("'Frame Time: {frame_time}' is not a positive number"),
            )
        })?;

    let mut values = Vec::with_capacity(declared * width);
    let mut frame_count = 0;
    for (line, text) in rest {
        if frame_count == declared {
            return Err(SyntaxError::new(
                line,
                format!("more frames than the {declared} that 'Frames:' declares"),
            ));
        }
        let before = values.len();
        for (column, token) in text.split_whitespace().enumerate() {
            let value = parse_finite(token).ok_or_else(|| {
                SyntaxError::new(
                    line,
                    format!(
                        "frame {frame_count}, value {}: '{token}' is not a number",
                        column + 1
                    ),
                )
            })?;
            values.push(value);
        }
        let found = values.len() - before;
        if found != width {
            return Err(SyntaxError::new(
                line,
                format!(
                    "frame {frame_count} has {found} values but the hierarchy has {width} channels"
                ),
            ));
        }
        frame_count += 1;
    }
    if frame_count < declared {
        return Err(SyntaxError::new(
            last_line,
            format!(
                "'Frames:' declares {declared} frames but the file holds {frame_count} (is it truncated?)"
            ),
        ));
    }
    Ok(Frames { frame_time, values })
}

/// The text after `label` on a header line such as `Frames: 10`.
fn header_value<'a>(line: usize, text: &'a str, label: &str) -> Result<&'a str, SyntaxError> {
    let normalised_label: Vec<&str> = label.split_whitespace().collect();
    let tokens: Vec<&str> = text.split_whitespace().collect();
    if tokens.len() == normalised_label.len() + 1
        && tokens[..normalised_label.len()] == normalised_label[..]
    {
        Ok(tokens[normalised_label.len()])
    } else {
        Err(SyntaxError::new(
            line,
            format!("expected '{label} <number>', found '{text}'"),
        ))
    }
}

fn parse_finite(token: &str) -> Option<f64> {
    token.parse::<f64>().ok().filter(|v| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    const REST: &str = "../shared/reference/genea2022-rest.bvh";
    const SMALL: &str = "HIERARCHY\nROOT hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n  JOINT spine\n  {\n    OFFSET 0 10 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n    End Site\n    {\n      OFFSET 0 5 0\n    }\n  }\n}\nMOTION\nFrames: 2\nFrame Time: 0.0333333\n1 2 3 10 20 30 1 2 3\n4 5 6 40 50 60 4 5 6\n";

    fn error_of(text: &str) -> SyntaxError {
        parse(text).unwrap_err()
    }

    #[test]
    fn reads_the_genea_rest_pose() {
        let m = Motion::read(Path::new(REST)).unwrap();
        assert_eq!(m.skeleton.joints().len(), 83);
        assert_eq!(m.frame_count(), 1);
        assert!((m.fps() - 30.0).abs() < 1e-4);
        assert_eq!(m.frame(0)[7], 93.2);
    }

    #[test]
    fn rest_bvh_and_skeleton_json_agree() {
        let from_bvh = Motion::read(Path::new(REST)).unwrap().skeleton;
        let from_json =
            Skeleton::load_json(Path::new("../shared/reference/genea2022-skeleton.json")).unwrap();
        assert!(from_bvh.same_hierarchy(&from_json));
        for (a, b) in from_bvh.joints().iter().zip(from_json.joints()) {
            assert!((a.offset - b.offset).length() < 1e-6, "{}", a.name);
        }
    }

    #[test]
    fn crlf_tabs_and_spaces_read_alike() {
        let crlf = SMALL.replace('\n', "\r\n").replace("  ", "\t");
        assert_eq!(parse(&crlf).unwrap(), parse(SMALL).unwrap());
    }

    #[test]
    fn write_then_read_is_exact_to_printed_precision() {
        let m = parse(SMALL).unwrap();
        let values: Vec<f64> = (0..18)
            .map(|i| (i as f64 * 1.234_567_891_3).sin() * 179.0)
            .collect();
        let m = Motion::new(m.skeleton, m.frame_time, values);
        let text = m.to_bvh_string();
        let back = parse(&text).unwrap();
        assert_eq!(back.skeleton, m.skeleton);
        for (a, b) in m.values.iter().zip(&back.values) {
            assert!((a - b).abs() <= 0.5e-6 + 1e-12, "{a} vs {b}");
        }
        assert_eq!(back.to_bvh_string(), text);
    }

    #[test]
    fn missing_brace_names_the_joint_and_its_line() {
        let text = SMALL.replace("    }\n  }\n}\n", "    }\n  }\n");
        let err = error_of(&text);
        assert!(
            err.message
                .contains("closing joint 'hips' (opened on line 3)"),
            "{err}"
        );
    }

    #[test]
    fn wrong_channel_count_is_reported() {
        let err = error_of(&SMALL.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation"));
        assert_eq!(err.line, 10);
        assert!(
            err.message.contains("declares 4 channels but lists 3"),
            "{err}"
        );
        let err = error_of(&SMALL.replace("CHANNELS 3 Zrotation", "CHANNELS 2 Zrotation"));
        assert!(
            err.message.contains("declares 2 channels but lists more"),
            "{err}"
        );
    }

    #[test]
    fn short_frame_and_bad_number_are_reported_with_line() {
        let err = error_of(&SMALL.replace("4 5 6 40 50 60 4 5 6", "4 5 6 40 50 60 4 5"));
        assert_eq!(err.line, 20);
        assert!(
            err.message
                .contains("frame 1 has 8 values but the hierarchy has 9 channels"),
            "{err}"
        );
        let err = error_of(&SMALL.replace("40 50", "40 fifty"));
        assert_eq!(err.line, 20);
        assert!(
            err.message.contains("value 5: 'fifty' is not a number"),
            "{err}"
        );
        let err = error_of(&SMALL.replace("40 50", "40 NaN"));
        assert!(err.message.contains("'NaN' is not a number"), "{err}");
    }

    #[test]
    fn truncated_files_are_reported() {
        let err = error_of(&SMALL.replace("4 5 6 40 50 60 4 5 6\n", ""));
        assert!(
            err.message
                .contains("declares 2 frames but the file holds 1"),
            "{err}"
        );
        let err = error_of(&SMALL[..SMALL.find("MOTION").unwrap()]);
        assert!(err.message.contains("no MOTION section"), "{err}");
    }

    #[test]
    fn reads_other_hierarchies() {
        for (file, joints, frames) in [("test_freebvh.bvh", 0, 69), ("test_mocapbank.bvh", 0, 455)]
        {
            let m = Motion::read(&Path::new("../shared/data/bvh").join(file)).unwrap();
            assert!(m.skeleton.joints().len() > joints, "{file}");
            assert_eq!(m.frame_count(), frames, "{file}");
            let again = parse(&m.to_bvh_string()).unwrap();
            assert!(again.skeleton.same_hierarchy(&m.skeleton));
        }
    }
}
