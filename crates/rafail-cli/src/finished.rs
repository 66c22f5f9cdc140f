//! A finished seed of `rafail demo --seeds`, kept for `--resume`: `seed-<N>/evals.postcard` (the
//! seed's evaluations without their per-step traces, as the summary over the seeds reads them,
//! NaN included) and, written after it, `seed-<N>/finished.json` (the settings that produced
//! them). `--resume` keeps a seed only when both are there, the settings equal the run's and the
//! evaluations decode; anything else is run again from scratch, so a resumed run's tables are
//! those of an uninterrupted one.

use std::io::Read;
use std::path::Path;

use rafail_eval::TaskEval;

const EVALS: &str = "evals.postcard";
const FINISHED: &str = "finished.json";
/// A seed's evaluations are a few megabytes; a larger file is not one.
const MAX_EVALS_BYTES: u64 = 1 << 30;
/// The settings are a few kilobytes.
const MAX_FINISHED_BYTES: u64 = 1 << 20;

/// Records `evals` as the finished run of `settings` in `dir`. Each file is written under a
/// temporary name and renamed, the marker last: an interrupted write leaves no marker.
pub fn record(dir: &Path, settings: &serde_json::Value, evals: &[TaskEval]) -> Result<(), String> {
    let bytes = postcard::to_stdvec(evals).map_err(|e| format!("{}: {e}", dir.display()))?;
    write_then_rename(&dir.join(EVALS), &bytes)?;
    let text = serde_json::to_string_pretty(settings).map_err(|e| e.to_string())?;
    write_then_rename(&dir.join(FINISHED), text.as_bytes())
}

/// The evaluations of the seed finished in `dir` under `settings`: `Ok(None)` when none was
/// (no marker), an error saying why a record cannot be kept (other settings, unreadable or
/// corrupt files).
pub fn load(dir: &Path, settings: &serde_json::Value) -> Result<Option<Vec<TaskEval>>, String> {
    let marker = dir.join(FINISHED);
    if !marker.exists() {
        return Ok(None);
    }
    let recorded: serde_json::Value =
        serde_json::from_slice(&read_bounded(&marker, MAX_FINISHED_BYTES)?)
            .map_err(|e| format!("{}: {e}", marker.display()))?;
    if recorded != *settings {
        return Err(format!(
            "{} was finished with other settings ({})",
            dir.display(),
            first_difference(&recorded, settings)
        ));
    }
    let path = dir.join(EVALS);
    let bytes = read_bounded(&path, MAX_EVALS_BYTES)?;
    postcard::from_bytes(&bytes)
        .map(Some)
        .map_err(|e| format!("{}: not a seed's evaluations: {e}", path.display()))
}

fn write_then_rename(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let partial = path.with_extension("partial");
    std::fs::write(&partial, bytes).map_err(|e| format!("{}: {e}", partial.display()))?;
    std::fs::rename(&partial, path).map_err(|e| format!("{}: {e}", path.display()))
}

fn read_bounded(path: &Path, limit: u64) -> Result<Vec<u8>, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut bytes = Vec::new();
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    if bytes.len() as u64 > limit {
        return Err(format!("{}: larger than {limit} bytes", path.display()));
    }
    Ok(bytes)
}

/// The first top-level setting whose value differs, for the message.
fn first_difference(recorded: &serde_json::Value, wanted: &serde_json::Value) -> String {
    let (Some(recorded), Some(wanted)) = (recorded.as_object(), wanted.as_object()) else {
        return "not a settings object".into();
    };
    wanted
        .iter()
        .find(|(key, value)| recorded.get(*key) != Some(*value))
        .map(|(key, _)| format!("`{key}` differs"))
        .or_else(|| {
            recorded
                .keys()
                .find(|key| !wanted.contains_key(*key))
                .map(|key| format!("`{key}` is not a setting of this build"))
        })
        .unwrap_or_else(|| "they differ".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rafail_eval::evaluate::EpisodeTruth;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir =
            std::env::temp_dir().join(format!("rafail-finished-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn evals() -> Vec<TaskEval> {
        let episode = EpisodeTruth {
            episode: 0,
            success: false,
            failure_step: Some(12),
            failure_relationship: Some("gripper-cup".into()),
            length: 40,
            mode: Some("drop".into()),
            perturbation: Some(f32::NAN),
            distractors: Some(1),
        };
        let method = rafail_eval::MethodEval {
            name: "RAFAIL (gate)".into(),
            hyperparameters: vec![("alpha".into(), "0.1".into())],
            verdicts: vec![rafail_eval::Verdict::from_alarm(Some((9, 1)))],
        };
        vec![TaskEval {
            task: "pickplace".into(),
            relationships: vec!["gripper-cup".into(), "cup-bowl".into()],
            rollouts: "rollouts.zarr".into(),
            calibration_rule: "detector".into(),
            max_success_len: 40,
            max_success_len_from: "rollouts".into(),
            methods: vec![method],
            episodes: vec![episode],
            traces: Vec::new(),
            alpha_sweep: Vec::new(),
            gate_recomputation_mismatches: Vec::new(),
            gate_threshold_deviation: Some(f32::NAN),
            calibration_episodes: 12,
            fresh_demos: None,
            coverage: Vec::new(),
            label_errors: Vec::new(),
            notes: vec!["a note".into()],
        }]
    }

    #[test]
    fn a_record_reads_back_bit_for_bit_under_its_own_settings_only() {
        let dir = scratch("roundtrip");
        let settings = serde_json::json!({"seed": 101, "rollouts": 120});
        assert_eq!(load(&dir, &settings), Ok(None), "nothing recorded yet");
        record(&dir, &settings, &evals()).unwrap();
        let back = load(&dir, &settings).unwrap().unwrap();
        // NaN != NaN: compare the encodings.
        assert_eq!(
            postcard::to_stdvec(&back).unwrap(),
            postcard::to_stdvec(&evals()).unwrap()
        );
        let other = serde_json::json!({"seed": 101, "rollouts": 60});
        let err = load(&dir, &other).unwrap_err();
        assert!(err.contains("other settings (`rollouts` differs)"), "{err}");
        let fewer = serde_json::json!({"seed": 101});
        let err = load(&dir, &fewer).unwrap_err();
        assert!(
            err.contains("`rollouts` is not a setting of this build"),
            "{err}"
        );
    }

    #[test]
    fn a_corrupt_or_oversized_record_is_an_error_not_a_panic() {
        let dir = scratch("corrupt");
        let settings = serde_json::json!({"seed": 7});
        record(&dir, &settings, &evals()).unwrap();
        let full = std::fs::read(dir.join(EVALS)).unwrap();
        for cut in [0, 1, full.len() / 2, full.len() - 1] {
            std::fs::write(dir.join(EVALS), &full[..cut]).unwrap();
            let err = load(&dir, &settings).unwrap_err();
            assert!(err.contains("not a seed's evaluations"), "{err}");
        }
        std::fs::write(dir.join(FINISHED), b"{not json").unwrap();
        assert!(load(&dir, &settings).unwrap_err().contains(FINISHED));
        let huge = std::fs::File::create(dir.join(FINISHED)).unwrap();
        huge.set_len(MAX_FINISHED_BYTES + 1).unwrap();
        assert!(load(&dir, &settings).unwrap_err().contains("larger than"));
    }
}
