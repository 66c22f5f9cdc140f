//! A finished seed of `rafail demo --seeds`, kept for `--resume`: `seed-<N>/evals.postcard` (the
//! seed's evaluations without their per-step traces, as the summary over the seeds reads them,
//! NaN included) and, written after it, `seed-<N>/finished.json` (the settings that produced
//! them, the binary's own hash among them). `--resume` keeps a seed only when both are there,
//! the settings equal the run's and the evaluations decode whole; a seed finished with other
//! settings stops the run (so a mistyped flag cannot cost finished seeds), and a seed without a
//! usable record is run again from scratch. A resumed run's tables are an uninterrupted one's.

use std::io::{Read, Write};
use std::path::Path;

use rafail_eval::TaskEval;

const EVALS: &str = "evals.postcard";
const FINISHED: &str = "finished.json";
/// A seed's evaluations are a few megabytes; a larger file is not one.
const MAX_EVALS_BYTES: u64 = 1 << 30;
/// The settings are a few kilobytes.
const MAX_FINISHED_BYTES: u64 = 1 << 20;

/// What `--resume` finds in a seed's directory.
#[derive(Debug, PartialEq)]
pub enum Record {
    /// No finished seed (no marker): run it.
    Absent,
    /// Finished with these settings: keep its evaluations.
    Kept(Vec<TaskEval>),
    /// Finished with other settings: the run must not replace it unasked.
    OtherSettings(String),
    /// A record that cannot be used (unreadable, corrupt): run the seed again.
    Unusable(String),
}

/// Records `evals` as the finished run of `settings` in `dir`. Each file is written under a
/// temporary name, synced and renamed, the marker last: an interrupted write leaves no marker.
pub fn record(dir: &Path, settings: &serde_json::Value, evals: &[TaskEval]) -> Result<(), String> {
    let bytes = postcard::to_stdvec(evals).map_err(|e| format!("{}: {e}", dir.display()))?;
    write_then_rename(&dir.join(EVALS), &bytes)?;
    let text = serde_json::to_string_pretty(settings).map_err(|e| e.to_string())?;
    write_then_rename(&dir.join(FINISHED), text.as_bytes())?;
    // The renames themselves reach the disk with the directory.
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| format!("{}: {e}", dir.display()))
}

/// What `dir` holds for a run with `settings` whose tasks are `tasks` (in order).
pub fn load(dir: &Path, settings: &serde_json::Value, tasks: &[&str]) -> Record {
    let marker = dir.join(FINISHED);
    if !marker.exists() {
        return Record::Absent;
    }
    let recorded: serde_json::Value = match read_bounded(&marker, MAX_FINISHED_BYTES)
        .and_then(|b| serde_json::from_slice(&b).map_err(|e| format!("{}: {e}", marker.display())))
    {
        Ok(recorded) => recorded,
        Err(e) => return Record::Unusable(e),
    };
    if recorded != *settings {
        return Record::OtherSettings(format!(
            "{} was finished with other settings ({})",
            dir.display(),
            first_difference(&recorded, settings)
        ));
    }
    let path = dir.join(EVALS);
    match read_bounded(&path, MAX_EVALS_BYTES).and_then(|bytes| decode_whole(&bytes, tasks)) {
        Ok(evals) => Record::Kept(evals),
        Err(e) => Record::Unusable(format!("{}: {e}", path.display())),
    }
}

/// The evaluations in `bytes`, which must be exactly one encoding, of `tasks` in order.
fn decode_whole(bytes: &[u8], tasks: &[&str]) -> Result<Vec<TaskEval>, String> {
    let (evals, rest): (Vec<TaskEval>, _) =
        postcard::take_from_bytes(bytes).map_err(|e| format!("not a seed's evaluations: {e}"))?;
    if !rest.is_empty() {
        return Err(format!(
            "not a seed's evaluations: {} bytes after them",
            rest.len()
        ));
    }
    let names: Vec<&str> = evals.iter().map(|e| e.task.as_str()).collect();
    if names != tasks {
        return Err(format!(
            "not a seed's evaluations: tasks {names:?}, the settings name {tasks:?}"
        ));
    }
    Ok(evals)
}

fn write_then_rename(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let partial = path.with_extension("partial");
    let written = std::fs::File::create(&partial).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    written.map_err(|e| format!("{}: {e}", partial.display()))?;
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

/// A hash of the running binary: a seed finished by another build (other code, the same
/// flags) is not kept. Read and hashed once per process (every seed's settings carry it).
pub fn build_hash() -> Result<String, String> {
    static HASH: std::sync::OnceLock<Result<String, String>> = std::sync::OnceLock::new();
    HASH.get_or_init(|| {
        let exe = std::env::current_exe().map_err(|e| format!("the running binary: {e}"))?;
        let bytes = std::fs::read(&exe).map_err(|e| format!("{}: {e}", exe.display()))?;
        Ok(format!(
            "{:016x}",
            firmware_like_runtime::hash::fnv1a64(&bytes)
        ))
    })
    .clone()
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
        let tasks = ["pickplace"];
        assert_eq!(load(&dir, &settings, &tasks), Record::Absent);
        record(&dir, &settings, &evals()).unwrap();
        let Record::Kept(back) = load(&dir, &settings, &tasks) else {
            panic!("not kept")
        };
        // NaN != NaN: compare the encodings.
        assert_eq!(
            postcard::to_stdvec(&back).unwrap(),
            postcard::to_stdvec(&evals()).unwrap()
        );
        let other = serde_json::json!({"seed": 101, "rollouts": 60});
        let Record::OtherSettings(err) = load(&dir, &other, &tasks) else {
            panic!("other settings kept")
        };
        assert!(err.contains("other settings (`rollouts` differs)"), "{err}");
        let fewer = serde_json::json!({"seed": 101});
        let Record::OtherSettings(err) = load(&dir, &fewer, &tasks) else {
            panic!("other settings kept")
        };
        assert!(
            err.contains("`rollouts` is not a setting of this build"),
            "{err}"
        );
        let Record::Unusable(err) = load(&dir, &settings, &["pouring"]) else {
            panic!("another task's evaluations kept")
        };
        assert!(err.contains("the settings name [\"pouring\"]"), "{err}");
        assert!(!dir.join("evals.partial").exists() && !dir.join("finished.partial").exists());
    }

    #[test]
    fn a_corrupt_or_oversized_record_is_unusable_not_a_panic() {
        let dir = scratch("corrupt");
        let settings = serde_json::json!({"seed": 7});
        let tasks = ["pickplace"];
        record(&dir, &settings, &evals()).unwrap();
        let full = std::fs::read(dir.join(EVALS)).unwrap();
        let mut longer = full.clone();
        longer.push(0);
        for bytes in [
            &full[..0],
            &full[..1],
            &full[..full.len() / 2],
            &full[..full.len() - 1],
            &longer[..],
            &[0][..],
        ] {
            std::fs::write(dir.join(EVALS), bytes).unwrap();
            let Record::Unusable(err) = load(&dir, &settings, &tasks) else {
                panic!("{} bytes kept", bytes.len())
            };
            assert!(err.contains("not a seed's evaluations"), "{err}");
        }
        std::fs::write(dir.join(FINISHED), b"{not json").unwrap();
        let Record::Unusable(err) = load(&dir, &settings, &tasks) else {
            panic!("kept")
        };
        assert!(err.contains(FINISHED), "{err}");
        let huge = std::fs::File::create(dir.join(FINISHED)).unwrap();
        huge.set_len(MAX_FINISHED_BYTES + 1).unwrap();
        let Record::Unusable(err) = load(&dir, &settings, &tasks) else {
            panic!("kept")
        };
        assert!(err.contains("larger than"), "{err}");
    }

    #[test]
    fn the_build_hash_is_the_binarys_and_stable() {
        let a = build_hash().unwrap();
        assert_eq!(a.len(), 16);
        assert_eq!(a, build_hash().unwrap());
    }
}
