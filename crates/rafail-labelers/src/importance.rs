//! The importance labeler `Imp(X) -> r in [0,1]^R`: training from window preferences with the
//! paper's strict and tie losses, and frame labels by a moving average of window scores (which
//! training then anchors on the demonstrations, [`crate::levels`]).
//!
//! The 4 frames of a window are stacked as 12 input channels of one CNN (early fusion) rather
//! than encoded one by one and concatenated: a window costs one CNN pass instead of four, and
//! the first convolution sees the frame-to-frame motion (an approaching gripper) directly.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor, TensorData};
use rafail_annotate::{Preference, WINDOW_LEN};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::images::{self, ChannelStats, EpisodeImages};
use crate::levels::ImportanceLevels;
use crate::losses::{strict_loss, tie_loss, to_vec};
use crate::resnet::{CnnConfig, ResNet};
use crate::train_util::{self, FrameBank};
use crate::{LossCurve, TrainStep};

/// Importance labeler settings (`[importance]` of train.toml).
///
/// Defaults are sized for one CPU core (about 17 s of training for 12 demonstrations): a
/// width-8 ResNet with four single-block stages on 48x48 inputs (96x96 frames area-halved) and a
/// stride-2 stem; 300 steps of 16 comparisons. `tau_imp = 0.1` makes a score difference of
/// 0.3 in the right direction cost about 0.05; `m_tie = 0.05` tolerates small differences on
/// ties, weighted like strict pairs (`lambda_tie = 1`). No brightness jitter: rendered
/// simulator frames have constant lighting (enable it for real cameras).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImportanceConfig {
    /// The CNN over the 12-channel window stack.
    pub cnn: CnnConfig,
    /// Hidden width of the MLP head.
    pub hidden: usize,
    /// Optimisation steps (Adam).
    pub steps: usize,
    /// Comparisons per step (two windows each).
    pub batch_pairs: usize,
    /// Peak learning rate (cosine decay to a tenth over the run).
    pub learning_rate: f64,
    /// Temperature `tau_imp` of the strict-preference loss.
    pub tau_imp: f32,
    /// Tie margin `m_tie`: score differences up to it are free for equal-importance labels.
    pub m_tie: f32,
    /// Weight `lambda_tie` of the tie loss.
    pub lambda_tie: f32,
    /// Brightness jitter: each training window's intensity is scaled by `1 +- jitter`
    /// (0 disables it).
    pub brightness_jitter: f32,
    /// Anchor each relationship's frame labels on the demonstrations' score range
    /// ([`crate::levels`]); `false` keeps the raw sigmoid scores (the paper's labels).
    pub anchor_levels: bool,
    /// A relationship whose median per-demonstration score range is at most this is unranked
    /// (its importance does not change during the task).
    pub min_range: f32,
    /// Importance of an unranked relationship at every frame (0: its gate stays closed).
    pub unranked_level: f32,
}

impl Default for ImportanceConfig {
    fn default() -> Self {
        ImportanceConfig {
            cnn: CnnConfig::default(),
            hidden: 64,
            steps: 300,
            batch_pairs: 16,
            learning_rate: 2e-3,
            tau_imp: 0.1,
            m_tie: 0.05,
            lambda_tie: 1.0,
            brightness_jitter: 0.0,
            anchor_levels: true,
            min_range: 0.1,
            unranked_level: 0.0,
        }
    }
}

impl ImportanceConfig {
    /// The anchors of `demos`' frame labels (`[frame][relationship]` each) under these
    /// settings, or `None` when `anchor_levels` is off.
    pub fn levels(&self, demos: &[&[f32]], relationships: usize) -> Option<ImportanceLevels> {
        self.anchor_levels.then(|| {
            ImportanceLevels::fit(demos, relationships, self.min_range, self.unranked_level)
        })
    }

    /// Checks every field; the message names it.
    pub fn validate(&self) -> Result<(), String> {
        const T: &str = "importance";
        self.cnn.validate().map_err(|e| format!("{T}.{e}"))?;
        train_util::positive(T, "hidden", self.hidden)?;
        train_util::positive(T, "steps", self.steps)?;
        train_util::positive(T, "batch_pairs", self.batch_pairs)?;
        train_util::positive_f(T, "learning_rate", self.learning_rate)?;
        train_util::positive_f(T, "tau_imp", f64::from(self.tau_imp))?;
        train_util::non_negative(T, "m_tie", f64::from(self.m_tie))?;
        train_util::non_negative(T, "lambda_tie", f64::from(self.lambda_tie))?;
        if !(0.0..1.0).contains(&self.min_range) {
            return Err(format!(
                "{T}.min_range is {}; expected a value in 0..1",
                self.min_range
            ));
        }
        if !(0.0..=1.0).contains(&self.unranked_level) {
            return Err(format!(
                "{T}.unranked_level is {}; expected a value in 0..=1",
                self.unranked_level
            ));
        }
        if !(0.0..1.0).contains(&self.brightness_jitter) {
            return Err(format!(
                "{T}.brightness_jitter is {}; expected a value in 0..1",
                self.brightness_jitter
            ));
        }
        Ok(())
    }
}

/// CNN + MLP head + sigmoid over a `[B, 12, S, S]` window stack.
#[derive(Module, Debug)]
struct ImportanceNet {
    cnn: ResNet,
    fc1: Linear,
    fc2: Linear,
}

impl ImportanceNet {
    fn new(config: &ImportanceConfig, relationships: usize, device: &Device) -> Self {
        ImportanceNet {
            cnn: config.cnn.init(3 * WINDOW_LEN, device),
            fc1: LinearConfig::new(config.cnn.out_features(), config.hidden).init(device),
            fc2: LinearConfig::new(config.hidden, relationships).init(device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let h = self.cnn.forward(x);
        sigmoid(self.fc2.forward(relu(self.fc1.forward(h))))
    }
}

/// `[B * WINDOW_LEN, 3, S, S]` frames to `[B, 12, S, S]` window stacks.
fn stack(frames: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = frames.dims();
    frames.reshape([n / WINDOW_LEN, WINDOW_LEN * c, h, w])
}

/// A trained importance labeler (inference only).
#[derive(Clone, Debug)]
pub struct ImportanceLabeler {
    net: ImportanceNet,
    device: Device,
    size: usize,
    stats: ChannelStats,
    relationships: usize,
}

/// Windows scored per forward pass when labelling.
const LABEL_BATCH: usize = 64;

impl ImportanceLabeler {
    /// Number of relationships R (scores per window and frame).
    pub fn relationships(&self) -> usize {
        self.relationships
    }

    /// Scores of the windows starting at `starts` of `ep` (windows clipped at the episode's end
    /// repeat its last frame): `[starts.len()][R]` in `[0, 1]`.
    pub fn score_windows(&self, ep: &EpisodeImages, starts: &[usize]) -> Vec<Vec<f32>> {
        if ep.frames == 0 || starts.is_empty() {
            return vec![Vec::new(); starts.len()];
        }
        let values = images::preprocess(ep, self.size, &self.stats);
        let s = self.size;
        let frames: Tensor<4> =
            Tensor::from_data(TensorData::new(values, [ep.frames, 3, s, s]), &self.device);
        let mut out = Vec::with_capacity(starts.len());
        for chunk in starts.chunks(LABEL_BATCH) {
            let mut idx = Vec::with_capacity(chunk.len() * WINDOW_LEN);
            for &start in chunk {
                for j in 0..WINDOW_LEN {
                    idx.push((start + j).min(ep.frames - 1));
                }
            }
            let x = stack(
                frames
                    .clone()
                    .select(0, crate::losses::indices(&idx, &self.device)),
            );
            let r = to_vec(self.net.forward(x));
            out.extend(r.chunks_exact(self.relationships).map(<[f32]>::to_vec));
        }
        out
    }

    /// Frame-wise importance `[T][R]`: every window start is scored, and a frame gets the mean
    /// score of the (up to 4) windows covering it.
    pub fn label_frames(&self, ep: &EpisodeImages) -> Vec<Vec<f32>> {
        let t = ep.frames;
        let starts: Vec<usize> = (0..t).collect();
        let scores = self.score_windows(ep, &starts);
        spread_to_frames(&scores, self.relationships)
    }
}

/// Moving average of window scores onto frames: frame `t` is covered by the windows starting
/// at `t - 3 ..= t` (those that exist).
pub(crate) fn spread_to_frames(scores: &[Vec<f32>], r: usize) -> Vec<Vec<f32>> {
    let t = scores.len();
    (0..t)
        .map(|frame| {
            let first = frame.saturating_sub(WINDOW_LEN - 1);
            let covering = &scores[first..=frame];
            let mut mean = vec![0.0; r];
            for s in covering {
                for (m, v) in mean.iter_mut().zip(s) {
                    *m += v / covering.len() as f32;
                }
            }
            mean
        })
        .collect()
}

/// Trains the importance labeler on `prefs` (windows index `episodes`) for `relationships`
/// relationships. Same inputs and seed give the same labeler on the same machine.
pub fn train_importance(
    device: &Device,
    episodes: &[EpisodeImages],
    prefs: &[Preference],
    relationships: usize,
    config: &ImportanceConfig,
    seed: u64,
    on_step: &mut dyn FnMut(TrainStep),
) -> Result<(ImportanceLabeler, LossCurve), String> {
    config.validate()?;
    if relationships == 0 {
        return Err("importance labeler: the task has no relationships".into());
    }
    train_util::check_inputs(episodes, prefs, Some(relationships))?;
    let ad = train_util::autodiff_device(device);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a2b_3c4d);
    let used = train_util::referenced(prefs, episodes.len());
    let bank = FrameBank::new(&ad, episodes, used, config.cnn.input_size);

    let mut net =
        train_util::seeded_init(&ad, seed, || ImportanceNet::new(config, relationships, &ad));
    let mut optim = AdamConfig::new()
        .with_grad_clipping(Some(burn::grad_clipping::GradientClippingConfig::Norm(1.0)))
        .init();
    let mut curve = LossCurve::new("importance", &["strict", "tie"]);
    let mut order: Vec<usize> = Vec::new();
    let b = config.batch_pairs.min(prefs.len());
    for step in 0..config.steps {
        // Epoch-wise shuffled batches of comparisons.
        if order.len() < b {
            let mut next: Vec<usize> = (0..prefs.len()).collect();
            next.shuffle(&mut rng);
            order.extend(next);
        }
        let batch: Vec<usize> = order.drain(..b).collect();
        let mut idx = Vec::with_capacity(2 * b * WINDOW_LEN);
        for &i in &batch {
            bank.window_frames(&prefs[i].window0, &mut idx);
        }
        for &i in &batch {
            bank.window_frames(&prefs[i].window1, &mut idx);
        }
        let x = stack(bank.gather(&idx));
        let x = train_util::brightness_jitter(x, config.brightness_jitter, &bank.stats, &mut rng);
        let r = net.forward(x);
        let r0 = r.clone().slice(0..b);
        let r1 = r.slice(b..2 * b);
        let delta: Tensor<1> = (r1 - r0).reshape([-1]);
        let y: Vec<i8> = batch
            .iter()
            .flat_map(|&i| prefs[i].importance.iter().copied())
            .collect();
        let strict = strict_loss(delta.clone(), &y, config.tau_imp);
        let tie = tie_loss(delta, &y, config.m_tie);
        let total = strict.clone() + tie.clone() * config.lambda_tie;
        let values = [to_vec(total.clone())[0], to_vec(strict)[0], to_vec(tie)[0]];
        if !values[0].is_finite() {
            return Err(format!(
                "importance training diverged at step {} (loss {}); lower importance.learning_rate",
                step + 1,
                values[0]
            ));
        }
        let grads = GradientsParams::from_grads(total.backward(), &net);
        let lr = train_util::learning_rate(config.learning_rate, step, config.steps);
        net = optim.step(lr, net, grads);
        curve.push(values[0], &values[1..]);
        on_step(TrainStep {
            step: step + 1,
            total_steps: config.steps,
            loss: values[0],
        });
    }
    let plain = device.clone().inner();
    Ok((
        ImportanceLabeler {
            net: net.valid(),
            device: plain,
            size: bank.size,
            stats: bank.stats,
            relationships,
        },
        curve,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_averages_covering_windows() {
        let scores: Vec<Vec<f32>> = (0..6).map(|s| vec![s as f32, 1.0]).collect();
        let frames = spread_to_frames(&scores, 2);
        assert_eq!(frames[0], vec![0.0, 1.0]);
        assert_eq!(frames[1], vec![0.5, 1.0]);
        assert_eq!(frames[3], vec![1.5, 1.0]);
        assert_eq!(frames[5], vec![3.5, 1.0]);
    }
}
