//! Preference annotation (METHOD.md 2.B): pairs of 4-frame windows from successful
//! demonstrations, each labelled with a per-relationship importance preference and a progress
//! preference in {-1, 0, +1}.
//!
//! [`annotate`] draws the window pairs of a store and labels them with an [`Annotator`]:
//! the [`oracle`] (ground truth of a simulated store, with VLM-like noise) or a [`vlm`] behind
//! an OpenAI-compatible chat-completions API. The result is written as `prefs.jsonl`
//! ([`pairs`]). For the same store, seed and pair count the windows are the same whatever the
//! annotator, and the oracle's file is byte-identical from run to run.
//!
//! Modules:
//! - [`pairs`]: the [`Window`] and [`Preference`] records and the `prefs.jsonl` format;
//! - [`sample`]: the successful demonstrations of a store and the seeded draw of window pairs;
//! - [`oracle`]: labels from ground-truth importance and progress, with error and tie rates;
//! - [`grid`]: the 2 x 2 PNG grid of a window's frames that the VLM sees;
//! - [`vlm`]: the chat-completions client: prompt, request, answer parsing, retries, cache.
#![warn(missing_docs)]

pub mod grid;
pub mod oracle;
pub mod pairs;
pub mod sample;
pub mod vlm;

pub use oracle::{Oracle, OracleConfig};
pub use pairs::{Preference, PreferenceFile, WINDOW_LEN, Window, read_jsonl, write_jsonl};
pub use sample::{Demo, sample_pairs, successful_demos};
pub use vlm::{Choice, VlmClient, VlmConfig, VlmStats};

use firmware_like_runtime::tables::TaskTable;
use rafail_data::EpisodeStore;

/// Who labels the pairs.
#[derive(Clone, Debug, PartialEq)]
pub enum Annotator {
    /// Ground truth with noise (simulated stores).
    Oracle(OracleConfig),
    /// A vision-language model over an OpenAI-compatible API.
    Vlm(VlmConfig),
}

impl Annotator {
    /// The header's `annotator` field: `oracle` or `vlm:<model>`.
    pub fn label(&self) -> String {
        match self {
            Annotator::Oracle(_) => "oracle".into(),
            Annotator::Vlm(config) => format!("vlm:{}", config.model),
        }
    }
}

/// What [`annotate`] does.
#[derive(Clone, Debug, PartialEq)]
pub struct AnnotateOptions {
    /// Window pairs to draw and label (`rafail annotate` default: 600).
    pub pairs: usize,
    /// Seed of the pair draw (and of the oracle's noise).
    pub seed: u64,
    /// Who labels.
    pub annotator: Annotator,
}

/// Strict and tie label counts of a preference set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LabelCounts {
    /// Importance labels of -1 or +1 (over all pairs and relationships).
    pub importance_strict: usize,
    /// Importance labels of 0.
    pub importance_ties: usize,
    /// Progress labels of -1 or +1.
    pub progress_strict: usize,
    /// Progress labels of 0.
    pub progress_ties: usize,
}

impl LabelCounts {
    /// Counts the labels of `prefs`.
    pub fn of(prefs: &[Preference]) -> Self {
        let mut counts = LabelCounts::default();
        for pref in prefs {
            for &y in &pref.importance {
                if y == 0 {
                    counts.importance_ties += 1;
                } else {
                    counts.importance_strict += 1;
                }
            }
            if pref.progress == 0 {
                counts.progress_ties += 1;
            } else {
                counts.progress_strict += 1;
            }
        }
        counts
    }
}

/// The result of [`annotate`].
#[derive(Clone, Debug, PartialEq)]
pub struct Annotation {
    /// The `prefs.jsonl` header.
    pub header: PreferenceFile,
    /// One preference per drawn pair, in draw order.
    pub prefs: Vec<Preference>,
    /// The VLM client's counters (requests, cache hits, retries); `None` for the oracle.
    pub vlm: Option<VlmStats>,
}

impl Annotation {
    /// Strict and tie counts of the labels.
    pub fn counts(&self) -> LabelCounts {
        LabelCounts::of(&self.prefs)
    }

    /// Writes the `prefs.jsonl` lines (header first).
    pub fn write(&self, out: &mut dyn std::io::Write) -> std::io::Result<()> {
        write_jsonl(out, &self.header, &self.prefs)
    }
}

/// Draws `options.pairs` window pairs from the successful demonstrations of `store` and labels
/// each with `options.annotator`, calling `on_pair` after each pair (a progress bar).
///
/// `store` must be opened for `table` ([`EpisodeStore::open_for_task`]), so that importance
/// columns and labels are in spec order. Errors: no successful demonstration, an oracle on a
/// store without ground truth, a VLM on a store without images, a VLM failure (naming the pair).
pub fn annotate(
    store: &EpisodeStore,
    table: &TaskTable,
    options: &AnnotateOptions,
    on_pair: &dyn Fn(),
) -> Result<Annotation, String> {
    let layout = store.layout();
    if layout.task != table.name || layout.relationships != table.relationships.len() {
        return Err(format!(
            "{}: the store (task `{}`, {} relationships) is not opened for task `{}` ({} \
             relationships); open it with EpisodeStore::open_for_task",
            store.path().display(),
            layout.task,
            layout.relationships,
            table.name,
            table.relationships.len()
        ));
    }
    if options.pairs == 0 {
        return Err("0 pairs requested; ask for at least one".into());
    }
    let demos = successful_demos(store)?;
    let pairs = sample_pairs(&demos, options.pairs, options.seed)?;
    let mut prefs = Vec::with_capacity(pairs.len());
    let vlm = match &options.annotator {
        Annotator::Oracle(config) => {
            let mut oracle = Oracle::new(store, &demos, *config, options.seed)?;
            for &(window0, window1) in &pairs {
                let (importance, progress) = oracle.label(window0, window1);
                prefs.push(Preference {
                    window0,
                    window1,
                    importance,
                    progress,
                });
                on_pair();
            }
            None
        }
        Annotator::Vlm(config) => {
            let mut client = VlmClient::new(config.clone())?;
            for (i, &(window0, window1)) in pairs.iter().enumerate() {
                let pair = |e: String| {
                    format!(
                        "pair {i} (episode {} step {} vs episode {} step {}): {e}",
                        window0.episode, window0.start, window1.episode, window1.start
                    )
                };
                let png0 = grid::window_png(store, window0)?;
                let png1 = grid::window_png(store, window1)?;
                let (importance, progress) = client.compare(table, &png0, &png1).map_err(pair)?;
                prefs.push(Preference {
                    window0,
                    window1,
                    importance,
                    progress,
                });
                on_pair();
            }
            Some(client.stats())
        }
    };
    let header = PreferenceFile {
        format: pairs::FORMAT_VERSION,
        task: table.name.to_string(),
        spec_hash: table.spec_hash,
        annotator: options.annotator.label(),
        window_len: WINDOW_LEN as u32,
        relationships: table.relationships.len() as u32,
    };
    Ok(Annotation { header, prefs, vlm })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_split_strict_and_ties() {
        let window = Window {
            episode: 0,
            start: 0,
        };
        let pref = |importance: Vec<i8>, progress| Preference {
            window0: window,
            window1: window,
            importance,
            progress,
        };
        let counts = LabelCounts::of(&[pref(vec![1, 0, -1], 0), pref(vec![0, 0, 1], -1)]);
        assert_eq!(
            counts,
            LabelCounts {
                importance_strict: 3,
                importance_ties: 3,
                progress_strict: 1,
                progress_ties: 1,
            }
        );
        assert_eq!(
            Annotator::Vlm(VlmConfig::new("http://x", "gemma")).label(),
            "vlm:gemma"
        );
    }
}
