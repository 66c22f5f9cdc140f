//! The oracle annotator: labels from a simulated store's ground truth, with VLM-like noise.
//!
//! A window's value is the mean over its [`WINDOW_LEN`] frames of the ground-truth importance of
//! each relationship (`data/importance`) and of the task progress (`data/progress`). A pair is
//! labelled by comparing the two windows' values:
//!
//! - `importance[k] = sign(imp1[k] - imp0[k])`, `0` when `|imp1[k] - imp0[k]| <=
//!   importance_margin`;
//! - `progress = sign(prog1 - prog0)` (+1: window 0 is earlier), `0` when `|prog1 - prog0| <=
//!   progress_margin`.
//!
//! Then each strict label independently (importance and progress alike) becomes a tie with
//! probability `tie_rate` (a VLM that cannot tell), else is wrong with probability
//! `error_rate`: reversed or turned into a tie, with equal chance. Ties from the margins stay
//! ties. The noise is drawn from its own ChaCha8 stream of the seed, two numbers per label
//! whatever the label, so the pairs do not depend on the noise settings and the noise pattern
//! does not depend on the margins.
//!
//! The defaults suit the simulator's ground truth (importance in {0, 0.5, 1} per phase,
//! progress rising by about 0.01 per frame over a 100-frame demonstration): a margin of 0.15
//! calls a window pair equal unless at least one of its four frames is in a phase of other
//! importance, and one of 0.05 calls progress equal within about five frames.

use rafail_data::EpisodeStore;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::pairs::{WINDOW_LEN, Window};
use crate::sample::Demo;

/// Settings of the oracle (module docs); every field is a CLI option of `rafail annotate`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OracleConfig {
    /// Window importances closer than this are labelled equal (default 0.15).
    pub importance_margin: f32,
    /// Window progresses closer than this are labelled equal (default 0.05).
    pub progress_margin: f32,
    /// Probability that a strict label is wrong: reversed or made a tie (default 0.1).
    pub error_rate: f64,
    /// Probability that a strict label is made a tie (default 0.05), checked before errors.
    pub tie_rate: f64,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig {
            importance_margin: 0.15,
            progress_margin: 0.05,
            error_rate: 0.1,
            tie_rate: 0.05,
        }
    }
}

impl OracleConfig {
    /// Checks the ranges: margins finite and >= 0, rates in [0, 1] with `error_rate + tie_rate
    /// <= 1`.
    pub fn validate(&self) -> Result<(), String> {
        for (name, margin) in [
            ("importance margin", self.importance_margin),
            ("progress margin", self.progress_margin),
        ] {
            if !(margin.is_finite() && margin >= 0.0) {
                return Err(format!("the {name} is {margin}; use a value >= 0"));
            }
        }
        for (name, rate) in [("error rate", self.error_rate), ("tie rate", self.tie_rate)] {
            if !(0.0..=1.0).contains(&rate) {
                return Err(format!("the {name} is {rate}; use a probability in [0, 1]"));
            }
        }
        if self.error_rate + self.tie_rate > 1.0 {
            return Err(format!(
                "the error rate {} and the tie rate {} add up to more than 1",
                self.error_rate, self.tie_rate
            ));
        }
        Ok(())
    }
}

/// The ground truth of the demonstrations, loaded once, and the noise stream.
#[derive(Debug)]
pub struct Oracle {
    config: OracleConfig,
    relationships: usize,
    /// Per store episode (None: not a demo): progress `[T]` and importance `[T * R]`.
    truth: Vec<Option<(Vec<f32>, Vec<f32>)>>,
    noise: ChaCha8Rng,
}

impl Oracle {
    /// Loads the ground truth of `demos` from `store` (opened for its task, so that the
    /// importance columns are the spec's relationships). Errors when the store has none.
    pub fn new(
        store: &EpisodeStore,
        demos: &[Demo],
        config: OracleConfig,
        seed: u64,
    ) -> Result<Self, String> {
        config.validate()?;
        let relationships = store.layout().relationships;
        let no_truth = || {
            format!(
                "{}: the store has no ground truth (data/progress and data/importance), which the \
                 oracle annotator labels from; annotate it with a VLM instead: \
                 --annotator vlm --endpoint URL --model NAME",
                store.path().display()
            )
        };
        if !store.layout().ground_truth {
            return Err(no_truth());
        }
        let mut truth = vec![None; store.len()];
        for demo in demos {
            let range = store.episode_range(demo.episode as usize);
            let progress = store.progress(range.clone()).map_err(|e| e.to_string())?;
            let importance = store.importance(range).map_err(|e| e.to_string())?;
            let (Some(progress), Some(importance)) = (progress, importance) else {
                return Err(no_truth());
            };
            truth[demo.episode as usize] = Some((progress, importance));
        }
        let mut noise = ChaCha8Rng::seed_from_u64(seed);
        noise.set_stream(1);
        Ok(Oracle {
            config,
            relationships,
            truth,
            noise,
        })
    }

    /// Mean ground-truth importance per relationship and mean progress over `window`.
    ///
    /// # Panics
    /// If the window's episode is not one of the demos the oracle was made for, or the window
    /// runs past its end.
    pub fn window_values(&self, window: Window) -> (Vec<f32>, f32) {
        let (progress, importance) = self.truth[window.episode as usize]
            .as_ref()
            .expect("window of a demo the oracle loaded");
        let r = self.relationships;
        let frames = window.start as usize..window.start as usize + WINDOW_LEN;
        let mean_progress = progress[frames.clone()].iter().sum::<f32>() / WINDOW_LEN as f32;
        let mut mean_importance = vec![0.0f32; r];
        for t in frames {
            for (k, sum) in mean_importance.iter_mut().enumerate() {
                *sum += importance[t * r + k];
            }
        }
        for value in &mut mean_importance {
            *value /= WINDOW_LEN as f32;
        }
        (mean_importance, mean_progress)
    }

    /// Labels one pair: the noiseless comparison, then the noise (module docs).
    pub fn label(&mut self, window0: Window, window1: Window) -> (Vec<i8>, i8) {
        let (imp0, prog0) = self.window_values(window0);
        let (imp1, prog1) = self.window_values(window1);
        let config = self.config;
        let importance = imp0
            .iter()
            .zip(&imp1)
            .map(|(a, b)| self.perturb(compare(*a, *b, config.importance_margin)))
            .collect();
        let progress = compare(prog0, prog1, config.progress_margin);
        (importance, self.perturb(progress))
    }

    fn perturb(&mut self, label: i8) -> i8 {
        let u: f64 = self.noise.random();
        let v: f64 = self.noise.random();
        if label == 0 {
            return 0;
        }
        if u < self.config.tie_rate {
            0
        } else if u < self.config.tie_rate + self.config.error_rate {
            if v < 0.5 { -label } else { 0 }
        } else {
            label
        }
    }
}

/// `sign(value1 - value0)` with ties within `margin`: +1 when window 1 has the larger value.
pub fn compare(value0: f32, value1: f32, margin: f32) -> i8 {
    let delta = value1 - value0;
    if delta.abs() <= margin {
        0
    } else if delta > 0.0 {
        1
    } else {
        -1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compare_follows_the_sign_convention() {
        // Window 1 more important: +1. Window 1 later in progress means window 0 is earlier: +1.
        assert_eq!(compare(0.0, 1.0, 0.15), 1);
        assert_eq!(compare(1.0, 0.0, 0.15), -1);
        assert_eq!(compare(0.5, 0.6, 0.15), 0);
        assert_eq!(compare(0.5, 0.65, 0.15), 0);
        assert_eq!(compare(0.2, 0.2, 0.0), 0);
    }

    #[test]
    fn validation_names_the_bad_setting() {
        assert!(OracleConfig::default().validate().is_ok());
        let bad = OracleConfig {
            error_rate: 1.5,
            ..OracleConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("error rate is 1.5"));
        let bad = OracleConfig {
            error_rate: 0.7,
            tie_rate: 0.6,
            ..OracleConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("add up"));
        let bad = OracleConfig {
            progress_margin: f32::NAN,
            ..OracleConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("progress margin"));
    }

    fn oracle(config: OracleConfig) -> Oracle {
        // One demo of 8 frames, R = 2: relationship 0 fades out, relationship 1 fades in.
        let progress: Vec<f32> = (0..8).map(|t| t as f32 / 7.0).collect();
        let importance = (0..8)
            .flat_map(|t| [if t < 4 { 1.0 } else { 0.0 }, t as f32 / 7.0])
            .collect();
        let mut noise = ChaCha8Rng::seed_from_u64(3);
        noise.set_stream(1);
        Oracle {
            config,
            relationships: 2,
            truth: vec![Some((progress, importance))],
            noise,
        }
    }

    #[test]
    fn noiseless_labels_and_window_means() {
        let mut oracle = oracle(OracleConfig {
            error_rate: 0.0,
            tie_rate: 0.0,
            ..OracleConfig::default()
        });
        let early = Window {
            episode: 0,
            start: 0,
        };
        let late = Window {
            episode: 0,
            start: 4,
        };
        let (imp, prog) = oracle.window_values(early);
        assert_eq!(imp[0], 1.0);
        assert!((imp[1] - 6.0 / 28.0).abs() < 1e-6);
        assert!((prog - 6.0 / 28.0).abs() < 1e-6);
        // Relationship 0 matters more early (window 0): -1; relationship 1 late (window 1): +1;
        // window 0 is earlier: progress +1.
        assert_eq!(oracle.label(early, late), (vec![-1, 1], 1));
        assert_eq!(oracle.label(late, early), (vec![1, -1], -1));
        let next = Window {
            episode: 0,
            start: 1,
        };
        // One frame apart: relationship 0 drops by 0.25 (strict), relationship 1 and progress
        // rise by 1/7 = 0.143, within the importance margin 0.15 but not the progress one.
        assert_eq!(oracle.label(early, next), (vec![-1, 0], 1));
    }

    #[test]
    fn noise_rates_are_honoured() {
        let mut oracle = oracle(OracleConfig {
            error_rate: 0.2,
            tie_rate: 0.1,
            ..OracleConfig::default()
        });
        let (w0, w1) = (
            Window {
                episode: 0,
                start: 0,
            },
            Window {
                episode: 0,
                start: 4,
            },
        );
        let n = 20_000u32;
        let (mut reversed, mut tied) = (0u32, 0u32);
        for _ in 0..n {
            let (_, progress) = oracle.label(w0, w1);
            match progress {
                -1 => reversed += 1,
                0 => tied += 1,
                _ => {}
            }
        }
        // Ties: 0.1 + 0.2 / 2 = 0.2; reversals: 0.2 / 2 = 0.1.
        let (tie_share, rev_share) = (
            f64::from(tied) / f64::from(n),
            f64::from(reversed) / f64::from(n),
        );
        assert!((tie_share - 0.2).abs() < 0.015, "{tie_share}");
        assert!((rev_share - 0.1).abs() < 0.015, "{rev_share}");
    }
}
