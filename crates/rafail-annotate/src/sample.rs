//! Which windows get compared: the successful demonstrations of a store ([`successful_demos`])
//! and the seeded draw of window pairs from them ([`sample_pairs`]).
//!
//! Each window of a pair is drawn independently, as in the paper: a demonstration uniformly at
//! random among the successful ones long enough for a window, then a start frame uniformly in
//! `0..=len - WINDOW_LEN`. A pair of two identical windows is redrawn (its labels would carry
//! no information). The draw uses ChaCha8 seeded with the seed alone, so the same seed gives
//! the same pairs on every platform, whatever annotator labels them.

use rafail_data::EpisodeStore;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::pairs::{WINDOW_LEN, Window};

/// A successful demonstration that windows can be drawn from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Demo {
    /// Episode index in the store.
    pub episode: u32,
    /// Steps of the episode (at least [`WINDOW_LEN`]).
    pub len: usize,
}

/// The successful episodes of `store` with at least [`WINDOW_LEN`] steps, in store order.
///
/// Errors when there is none (failed episodes are never annotated: the labelers learn from
/// successful demonstrations only), naming how many episodes failed or were too short.
pub fn successful_demos(store: &EpisodeStore) -> Result<Vec<Demo>, String> {
    let mut demos = Vec::new();
    let (mut failed, mut short) = (0usize, 0usize);
    for i in 0..store.len() {
        let labels = store.labels(i).map_err(|e| e.to_string())?;
        if !labels.success {
            failed += 1;
            continue;
        }
        let len = store.episode_len(i);
        if len < WINDOW_LEN {
            short += 1;
            continue;
        }
        let (Ok(episode), Ok(_)) = (u32::try_from(i), u32::try_from(len)) else {
            return Err(format!(
                "{}: episode {i} of {len} steps is beyond the u32 indices of prefs.jsonl",
                store.path().display()
            ));
        };
        demos.push(Demo { episode, len });
    }
    if demos.is_empty() {
        return Err(format!(
            "{}: no successful episode with at least {WINDOW_LEN} steps to annotate \
             ({} episodes: {failed} failed, {short} successful but shorter than {WINDOW_LEN} steps); \
             annotate a store of successful demonstrations",
            store.path().display(),
            store.len()
        ));
    }
    Ok(demos)
}

/// Draws `n` window pairs from `demos` (see the module docs), deterministic in `seed`.
///
/// Errors when `demos` holds fewer than two distinct windows, so that no distinct pair exists.
pub fn sample_pairs(demos: &[Demo], n: usize, seed: u64) -> Result<Vec<(Window, Window)>, String> {
    let windows: usize = demos.iter().map(|d| d.len + 1 - WINDOW_LEN).sum();
    if windows < 2 {
        return Err(format!(
            "the successful demonstrations hold {windows} window(s) of {WINDOW_LEN} frames; \
             at least two are needed to form a pair"
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let draw = |rng: &mut ChaCha8Rng| {
        let demo = demos[rng.random_range(0..demos.len())];
        let start = rng.random_range(0..=demo.len - WINDOW_LEN);
        Window {
            episode: demo.episode,
            // Demo lengths fit u32 (checked by `successful_demos`; callers passing their own
            // demos get a saturated start rather than a wrapped one).
            start: u32::try_from(start).unwrap_or(u32::MAX),
        }
    };
    let mut pairs = Vec::with_capacity(n);
    while pairs.len() < n {
        let window0 = draw(&mut rng);
        let window1 = draw(&mut rng);
        if window0 != window1 {
            pairs.push((window0, window1));
        }
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_are_seeded_in_range_and_distinct() {
        let demos = [
            Demo {
                episode: 0,
                len: 10,
            },
            Demo { episode: 3, len: 4 },
            Demo {
                episode: 5,
                len: 30,
            },
        ];
        let a = sample_pairs(&demos, 500, 9).unwrap();
        let b = sample_pairs(&demos, 500, 9).unwrap();
        let c = sample_pairs(&demos, 500, 10).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.len(), 500);
        let mut seen_episodes = [false; 6];
        for (w0, w1) in &a {
            assert_ne!(w0, w1);
            for w in [w0, w1] {
                let demo = demos.iter().find(|d| d.episode == w.episode).unwrap();
                assert!(w.start as usize + WINDOW_LEN <= demo.len, "{w:?}");
                seen_episodes[w.episode as usize] = true;
            }
        }
        assert_eq!(seen_episodes, [true, false, false, true, false, true]);
        // The last start frame of the long demo is reachable.
        assert!(
            a.iter()
                .any(|(w0, w1)| [w0, w1].iter().any(|w| w.episode == 5 && w.start == 26))
        );
    }

    #[test]
    fn a_single_window_cannot_form_a_pair() {
        let err = sample_pairs(&[Demo { episode: 0, len: 4 }], 1, 0).unwrap_err();
        assert!(err.contains("1 window(s)"), "{err}");
        assert!(
            sample_pairs(&[Demo { episode: 0, len: 5 }], 3, 0)
                .unwrap()
                .iter()
                .all(|(a, b)| a != b)
        );
    }
}
