//! The progress labeler `Prog(I_1:T) -> p`: per-frame CNN features, a BiLSTM over the whole
//! episode, an MLP predicting positive increments, and the normalised cumulative sum as
//! progress (monotone, `p_1 = 0`, `p_T = 1`). Trained with the rank, same-margin and jump losses
//! on the comparisons [`crate::filter`] retains.
//!
//! A training step draws a few episodes, runs the model on each of them whole, and uses every
//! retained comparison whose two windows lie in those episodes, so comparisons across episodes
//! compare the progress each episode's own sequence gives.

use burn::module::Module;
use burn::nn::{BiLstm, BiLstmConfig, Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use rafail_annotate::{Preference, WINDOW_LEN};
use rand::SeedableRng;
use rand::seq::{IndexedRandom, SliceRandom};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::filter::{FilterConfig, Filtered, filter_comparisons};
use crate::images::{self, ChannelStats, EpisodeImages};
use crate::losses::{
    increments, indices, jump_loss, progress_from_increments, rank_loss, same_loss, to_vec,
    window_progress,
};
use crate::resnet::{CnnConfig, ResNet};
use crate::train_util::{self, FrameBank};
use crate::{LossCurve, TrainStep};

/// Progress labeler settings (`[progress]` of train.toml).
///
/// Defaults are sized for one CPU core (about 40 s of training for 12 demonstrations): a
/// width-8 ResNet with three single-block stages on 48x48 inputs, stride-2 stem and max pool
/// (12x12 after the stem); a BiLSTM of 32 units per direction; 120 steps of 4 whole episodes.
/// `tau_prog = 0.05` and `m_same = 0.03` match the scale of window progress differences
/// (neighbouring windows of a 100-frame episode differ by about 0.01-0.04); `gamma = 4` leaves
/// increments up to four uniform steps free (short phases move fast) with a light
/// `lambda_jump = 0.05`. A learning rate of 1e-3 (2e-3 was measurably worse).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProgressConfig {
    /// The per-frame CNN.
    pub cnn: CnnConfig,
    /// Hidden units of each direction of the BiLSTM.
    pub lstm_hidden: usize,
    /// Hidden width of the increment MLP.
    pub head_hidden: usize,
    /// Optimisation steps (Adam).
    pub steps: usize,
    /// Episodes run whole per step (their comparisons make the batch).
    pub episodes_per_step: usize,
    /// Peak learning rate (cosine decay to a tenth over the run).
    pub learning_rate: f64,
    /// Temperature `tau_prog` of the ranking loss.
    pub tau_prog: f32,
    /// Margin `m_same`: progress differences up to it are free for equal-progress labels.
    pub m_same: f32,
    /// Jump threshold `gamma`, in units of the uniform increment `1 / (T - 1)`.
    pub gamma: f32,
    /// Weight `lambda_rank` of the ranking loss.
    pub lambda_rank: f32,
    /// Weight `lambda_same` of the same-margin loss.
    pub lambda_same: f32,
    /// Weight `lambda_jump` of the jump penalty.
    pub lambda_jump: f32,
    /// The `epsilon` of the increments and of the normalisation.
    pub eps: f32,
    /// Comparison filtering is redone with the current model every this many steps (it is
    /// always done before the first step, where the untrained model's progress is close to
    /// normalised time); 0 filters only once.
    pub refilter_every: usize,
    /// Comparison filtering.
    pub filter: FilterConfig,
    /// Brightness jitter: each training frame's intensity is scaled by `1 +- jitter`
    /// (0 disables it).
    pub brightness_jitter: f32,
}

impl Default for ProgressConfig {
    fn default() -> Self {
        ProgressConfig {
            cnn: CnnConfig {
                input_size: 48,
                width: 8,
                blocks: vec![1, 1, 1],
                stem_stride: 2,
                stem_pool: true,
            },
            lstm_hidden: 32,
            head_hidden: 32,
            steps: 120,
            episodes_per_step: 4,
            learning_rate: 1e-3,
            tau_prog: 0.05,
            m_same: 0.03,
            gamma: 4.0,
            lambda_rank: 1.0,
            lambda_same: 1.0,
            lambda_jump: 0.05,
            eps: 1e-4,
            refilter_every: 40,
            filter: FilterConfig::default(),
            brightness_jitter: 0.0,
        }
    }
}

impl ProgressConfig {
    /// Checks every field; the message names it.
    pub fn validate(&self) -> Result<(), String> {
        const T: &str = "progress";
        self.cnn.validate().map_err(|e| format!("{T}.{e}"))?;
        self.filter.validate()?;
        train_util::positive(T, "lstm_hidden", self.lstm_hidden)?;
        train_util::positive(T, "head_hidden", self.head_hidden)?;
        train_util::positive(T, "steps", self.steps)?;
        train_util::positive(T, "episodes_per_step", self.episodes_per_step)?;
        train_util::positive_f(T, "learning_rate", self.learning_rate)?;
        train_util::positive_f(T, "tau_prog", f64::from(self.tau_prog))?;
        train_util::positive_f(T, "eps", f64::from(self.eps))?;
        for (name, v) in [
            ("m_same", self.m_same),
            ("gamma", self.gamma),
            ("lambda_rank", self.lambda_rank),
            ("lambda_same", self.lambda_same),
            ("lambda_jump", self.lambda_jump),
        ] {
            train_util::non_negative(T, name, f64::from(v))?;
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

/// CNN per frame, BiLSTM over the episode, MLP to raw increments.
#[derive(Module, Debug)]
struct ProgressNet {
    cnn: ResNet,
    lstm: BiLstm,
    fc1: Linear,
    fc2: Linear,
}

/// Row-major `[E, Tmax]` index tables for running the BiLSTM over episodes of different
/// lengths in one batch.
struct SeqIndex {
    tmax: usize,
    /// Frame of `(e, t)` in the concatenated frames, the last frame repeated past the end.
    forward: Vec<usize>,
    /// Frame of `(e, t)` of the episode reversed (`T_e - 1 - t`), padding after its end, so
    /// that the forward-running LSTM never sees padding before valid steps.
    reversed: Vec<usize>,
    /// Position in the reversed run's output of `(e, t)`.
    unreverse: Vec<usize>,
}

impl SeqIndex {
    fn new(lengths: &[usize]) -> Self {
        let tmax = lengths.iter().copied().max().unwrap_or(0);
        let (mut forward, mut reversed, mut unreverse) = (vec![], vec![], vec![]);
        let mut off = 0;
        for (e, &len) in lengths.iter().enumerate() {
            for t in 0..tmax {
                forward.push(off + t.min(len - 1));
                reversed.push(off + if t < len { len - 1 - t } else { 0 });
                unreverse.push(e * tmax + if t < len { len - 1 - t } else { t });
            }
            off += len;
        }
        SeqIndex {
            tmax,
            forward,
            reversed,
            unreverse,
        }
    }
}

impl ProgressNet {
    fn new(config: &ProgressConfig, device: &Device) -> Self {
        let features = config.cnn.out_features();
        ProgressNet {
            cnn: config.cnn.init(3, device),
            lstm: BiLstmConfig::new(features, config.lstm_hidden, true).init(device),
            fc1: LinearConfig::new(2 * config.lstm_hidden, config.head_hidden).init(device),
            fc2: LinearConfig::new(config.head_hidden, 1).init(device),
        }
    }

    /// Weights `[E, Tmax - 1]` and progress `[E, Tmax]` of episodes whose frames are
    /// concatenated in `frames` (`lengths[e] >= 2` each).
    fn forward(&self, frames: Tensor<4>, lengths: &[usize], eps: f32) -> (Tensor<2>, Tensor<2>) {
        let device = frames.device();
        let h = self.cnn.forward(frames);
        let [_, f] = h.dims();
        let e = lengths.len();
        let ix = SeqIndex::new(lengths);
        let tmax = ix.tmax;
        let xf: Tensor<3> = h
            .clone()
            .select(0, indices(&ix.forward, &device))
            .reshape([e, tmax, f]);
        let xr: Tensor<3> = h
            .select(0, indices(&ix.reversed, &device))
            .reshape([e, tmax, f]);
        let (of, _) = self.lstm.forward.forward(xf, None);
        let (orr, _) = self.lstm.reverse.forward(xr, None);
        let hd = self.lstm.d_hidden;
        let or: Tensor<3> = orr
            .reshape([e * tmax, hd])
            .select(0, indices(&ix.unreverse, &device))
            .reshape([e, tmax, hd]);
        let u: Tensor<2> = Tensor::cat(vec![of, or], 2).reshape([e * tmax, 2 * hd]);
        let z: Tensor<2> = self
            .fc2
            .forward(relu(self.fc1.forward(u)))
            .reshape([e, tmax]);
        // Increments Delta_1..Delta_{T-1} come from u_1..u_{T-1}.
        let delta = increments(z.slice([0..e, 0..tmax - 1]), eps);
        progress_from_increments(delta, lengths, eps)
    }
}

/// A trained progress labeler (inference only).
#[derive(Clone, Debug)]
pub struct ProgressLabeler {
    net: ProgressNet,
    device: Device,
    size: usize,
    stats: ChannelStats,
    eps: f32,
}

impl ProgressLabeler {
    /// Frame-wise progress `[T]`: 0 at the first frame, 1 at the last, non-decreasing.
    pub fn label_frames(&self, ep: &EpisodeImages) -> Vec<f32> {
        match ep.frames {
            0 => return Vec::new(),
            1 => return vec![0.0],
            _ => {}
        }
        let values = images::preprocess(ep, self.size, &self.stats);
        let s = self.size;
        let frames = Tensor::from_data(TensorData::new(values, [ep.frames, 3, s, s]), &self.device);
        let (_, p) = self.net.forward(frames, &[ep.frames], self.eps);
        to_vec(p)
    }
}

/// Predicted progress of every referenced episode with the current model (inference mode),
/// `None` for episodes not referenced.
fn predict_all(net: &ProgressNet, bank: &FrameBank, eps: f32) -> Vec<Option<Vec<f32>>> {
    let valid = net.valid();
    let mut out = vec![None; bank.lengths.len()];
    for &e in &bank.used {
        let len = bank.lengths[e];
        let off = bank.offsets[e].expect("referenced");
        if len < 2 {
            out[e] = Some(vec![0.0; len]);
            continue;
        }
        let idx: Vec<usize> = (off..off + len).collect();
        let frames = bank.gather(&idx).inner();
        let (_, p) = valid.forward(frames, &[len], eps);
        out[e] = Some(to_vec(p));
    }
    out
}

/// Mean of `p` over a window (clipped at the end).
fn window_mean(p: &[f32], start: usize) -> f32 {
    (0..WINDOW_LEN)
        .map(|j| p[(start + j).min(p.len() - 1)])
        .sum::<f32>()
        / WINDOW_LEN as f32
}

/// Trains the progress labeler on the progress labels of `prefs` (windows index `episodes`).
/// Same inputs and seed give the same labeler on the same machine.
pub fn train_progress(
    device: &Device,
    episodes: &[EpisodeImages],
    prefs: &[Preference],
    config: &ProgressConfig,
    seed: u64,
    on_step: &mut dyn FnMut(TrainStep),
) -> Result<(ProgressLabeler, LossCurve), String> {
    config.validate()?;
    train_util::check_inputs(episodes, prefs, None)?;
    let used = train_util::referenced(prefs, episodes.len());
    if let Some(&e) = used.iter().find(|&&e| episodes[e].frames < 2) {
        return Err(format!(
            "progress labeler: episode {e} has {} frame(s); progress needs at least 2",
            episodes[e].frames
        ));
    }
    let ad = train_util::autodiff_device(device);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e9_7ab1);
    let bank = FrameBank::new(&ad, episodes, used, config.cnn.input_size);
    let mut net = train_util::seeded_init(&ad, seed, || ProgressNet::new(config, &ad));
    let mut optim = AdamConfig::new()
        .with_grad_clipping(Some(burn::grad_clipping::GradientClippingConfig::Norm(1.0)))
        .init();
    let mut curve = LossCurve::new("progress", &["rank", "same", "jump"]);
    let mut retained: Vec<usize> = Vec::new();
    for step in 0..config.steps {
        let refilter =
            step == 0 || (config.refilter_every > 0 && step % config.refilter_every == 0);
        if refilter {
            retained = if config.filter.enabled {
                let p = predict_all(&net, &bank, config.eps);
                let predicted: Vec<(f32, f32)> = prefs
                    .iter()
                    .map(|c| {
                        let at = |w: &rafail_annotate::Window| {
                            window_mean(p[w.episode as usize].as_ref().unwrap(), w.start as usize)
                        };
                        (at(&c.window0), at(&c.window1))
                    })
                    .collect();
                filter_comparisons(prefs, &bank.lengths, &predicted, &config.filter, &mut rng)
                    .indices()
            } else {
                Filtered::all(prefs).indices()
            };
            if retained.is_empty() {
                return Err("progress labeler: comparison filtering retained nothing".into());
            }
        }

        // Episodes of the step: those of one random retained comparison, then random others.
        let anchor = &prefs[*retained.choose(&mut rng).expect("non-empty")];
        let mut chosen = vec![
            anchor.window0.episode as usize,
            anchor.window1.episode as usize,
        ];
        let mut others: Vec<usize> = bank
            .used
            .iter()
            .copied()
            .filter(|e| !chosen.contains(e))
            .collect();
        others.shuffle(&mut rng);
        chosen.extend(others);
        chosen.dedup();
        chosen.truncate(config.episodes_per_step.max(2));
        chosen.sort_unstable();
        chosen.dedup();
        let row_of = |e: usize| chosen.iter().position(|&c| c == e);
        let batch: Vec<usize> = retained
            .iter()
            .copied()
            .filter(|&i| {
                row_of(prefs[i].window0.episode as usize).is_some()
                    && row_of(prefs[i].window1.episode as usize).is_some()
            })
            .collect();

        let lengths: Vec<usize> = chosen.iter().map(|&e| bank.lengths[e]).collect();
        let mut idx = Vec::new();
        for &e in &chosen {
            let off = bank.offsets[e].expect("referenced");
            idx.extend(off..off + bank.lengths[e]);
        }
        let x = bank.gather(&idx);
        let x = train_util::brightness_jitter(x, config.brightness_jitter, &bank.stats, &mut rng);
        let (w, p) = net.forward(x, &lengths, config.eps);

        let mut windows = Vec::with_capacity(2 * batch.len());
        for &i in &batch {
            let w0 = prefs[i].window0;
            let e = w0.episode as usize;
            windows.push((row_of(e).unwrap(), w0.start as usize, bank.lengths[e]));
        }
        for &i in &batch {
            let w1 = prefs[i].window1;
            let e = w1.episode as usize;
            windows.push((row_of(e).unwrap(), w1.start as usize, bank.lengths[e]));
        }
        let n = batch.len();
        let pw = window_progress(p, &windows, WINDOW_LEN);
        let delta = pw.clone().slice(0..n) - pw.slice(n..2 * n);
        let y: Vec<i8> = batch.iter().map(|&i| prefs[i].progress).collect();
        let rank = rank_loss(delta.clone(), &y, config.tau_prog);
        let same = same_loss(delta, &y, config.m_same);
        let jump = jump_loss(w, &lengths, config.gamma);
        let total = rank.clone() * config.lambda_rank
            + same.clone() * config.lambda_same
            + jump.clone() * config.lambda_jump;
        let values = [
            to_vec(total.clone())[0],
            to_vec(rank)[0],
            to_vec(same)[0],
            to_vec(jump)[0],
        ];
        if !values[0].is_finite() {
            return Err(format!(
                "progress training diverged at step {} (loss {}); lower progress.learning_rate",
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
    Ok((
        ProgressLabeler {
            net: net.valid(),
            device: device.clone().inner(),
            size: bank.size,
            stats: bank.stats,
            eps: config.eps,
        },
        curve,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_indices_pad_after_the_end() {
        let ix = SeqIndex::new(&[3, 2]);
        assert_eq!(ix.tmax, 3);
        assert_eq!(ix.forward, vec![0, 1, 2, 3, 4, 4]);
        assert_eq!(ix.reversed, vec![2, 1, 0, 4, 3, 3]);
        assert_eq!(ix.unreverse, vec![2, 1, 0, 4, 3, 5]);
    }

    #[test]
    fn untrained_model_gives_monotone_progress() {
        let device = Device::flex();
        device.seed(3);
        let config = ProgressConfig {
            cnn: CnnConfig {
                input_size: 8,
                width: 2,
                blocks: vec![1],
                stem_stride: 1,
                stem_pool: false,
            },
            lstm_hidden: 3,
            head_hidden: 4,
            ..ProgressConfig::default()
        };
        let net = ProgressNet::new(&config, &device);
        let frames = Tensor::random(
            [9, 3, 8, 8],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let (w, p) = net.valid().forward(frames, &[5, 4], 1e-4);
        assert_eq!(w.dims(), [2, 4]);
        let p = to_vec(p);
        for row in p.chunks(5) {
            assert_eq!(row[0], 0.0);
            assert!(row.windows(2).all(|x| x[1] >= x[0]), "{row:?}");
            assert!((row[4] - 1.0).abs() < 1e-5);
        }
    }
}
