//! The preference records and their file format, `prefs.jsonl`.
//!
//! One JSON object per line. The first line is a header ([`PreferenceFile`]: format version,
//! task, spec hash, annotator, window length); every further line is one [`Preference`]:
//!
//! ```json
//! {"window0":{"episode":3,"start":17},"window1":{"episode":8,"start":40},"importance":[1,0,-1],"progress":1}
//! ```
//!
//! Signs follow the paper (section III-B): `importance[k] = -1` when relationship `k` is more
//! important in window 0, `+1` when more important in window 1, `0` when equal;
//! `progress = +1` when window 0 comes before window 1 in task progress, `-1` when after, `0`
//! when both show the same progress.

use std::io::{BufRead, Write};

use serde::{Deserialize, Serialize};

/// Frames per window (the paper's `L = 4`).
pub const WINDOW_LEN: usize = 4;

/// Version of the `prefs.jsonl` layout (the header's `format`).
pub const FORMAT_VERSION: u32 = 1;

/// A window of [`WINDOW_LEN`] consecutive frames of one episode of the store.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Window {
    /// Episode index in the store.
    pub episode: u32,
    /// First frame, as a step within the episode.
    pub start: u32,
}

/// One annotated window pair.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Preference {
    /// The first window, `X^(0)`.
    pub window0: Window,
    /// The second window, `X^(1)`.
    pub window1: Window,
    /// Per relationship in spec order: -1 (more important in window 0), 0, +1.
    pub importance: Vec<i8>,
    /// +1 when window 0 is earlier in task progress, -1 when later, 0 when the same.
    pub progress: i8,
}

/// The header line of a `prefs.jsonl` file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PreferenceFile {
    /// [`FORMAT_VERSION`].
    pub format: u32,
    /// Task name (spec).
    pub task: String,
    /// Spec hash of the task.
    pub spec_hash: u64,
    /// Which annotator produced the labels (`oracle`, `vlm:<model>`).
    pub annotator: String,
    /// Frames per window.
    pub window_len: u32,
    /// Number of relationships (length of every `importance`).
    pub relationships: u32,
}

/// Writes the header and the preferences, one JSON object per line.
pub fn write_jsonl(
    out: &mut dyn Write,
    header: &PreferenceFile,
    prefs: &[Preference],
) -> std::io::Result<()> {
    serde_json::to_writer(&mut *out, header)?;
    out.write_all(b"\n")?;
    for pref in prefs {
        serde_json::to_writer(&mut *out, pref)?;
        out.write_all(b"\n")?;
    }
    Ok(())
}

/// Reads a `prefs.jsonl` file; errors name the line and what is wrong with it.
pub fn read_jsonl(input: &mut dyn BufRead) -> Result<(PreferenceFile, Vec<Preference>), String> {
    let mut lines = input.lines().enumerate();
    let header: PreferenceFile = match lines.next() {
        None => return Err("line 1: empty file; expected the header line".into()),
        Some((_, line)) => {
            let line = line.map_err(|e| format!("line 1: {e}"))?;
            serde_json::from_str(&line)
                .map_err(|e| format!("line 1: not a prefs.jsonl header: {e}"))?
        }
    };
    if header.format != FORMAT_VERSION {
        return Err(format!(
            "line 1: prefs.jsonl format {} is not supported (this build reads format {FORMAT_VERSION})",
            header.format
        ));
    }
    let mut prefs = Vec::new();
    for (index, line) in lines {
        let number = index + 1;
        let line = line.map_err(|e| format!("line {number}: {e}"))?;
        if line.trim().is_empty() {
            continue;
        }
        let pref: Preference =
            serde_json::from_str(&line).map_err(|e| format!("line {number}: {e}"))?;
        if pref.importance.len() != header.relationships as usize {
            return Err(format!(
                "line {number}: {} importance labels, the header says {} relationships",
                pref.importance.len(),
                header.relationships
            ));
        }
        if pref
            .importance
            .iter()
            .chain([&pref.progress])
            .any(|y| !(-1..=1).contains(y))
        {
            return Err(format!("line {number}: labels must be -1, 0 or +1"));
        }
        prefs.push(pref);
    }
    Ok((header, prefs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jsonl_round_trip_and_refusals() {
        let header = PreferenceFile {
            format: FORMAT_VERSION,
            task: "pickplace".into(),
            spec_hash: 42,
            annotator: "oracle".into(),
            window_len: WINDOW_LEN as u32,
            relationships: 3,
        };
        let prefs = vec![Preference {
            window0: Window {
                episode: 1,
                start: 2,
            },
            window1: Window {
                episode: 3,
                start: 4,
            },
            importance: vec![1, 0, -1],
            progress: -1,
        }];
        let mut bytes = Vec::new();
        write_jsonl(&mut bytes, &header, &prefs).unwrap();
        let (h, p) = read_jsonl(&mut bytes.as_slice()).unwrap();
        assert_eq!((h, p), (header, prefs));

        let bad = String::from_utf8(bytes)
            .unwrap()
            .replace("[1,0,-1]", "[1,0]");
        let err = read_jsonl(&mut bad.as_bytes()).unwrap_err();
        assert!(err.starts_with("line 2: 2 importance labels"), "{err}");
    }
}
