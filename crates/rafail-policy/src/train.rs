//! Training on the demonstrations: the flow-matching loss on the action chunks plus the heads'
//! MSE against the importance and progress labels, Adam with a cosine-decayed learning rate.

use std::time::Instant;

use burn::grad_clipping::GradientClippingConfig;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

use crate::config::PolicyConfig;
use crate::dataset::{
    Demonstrations, Sample, draw_points, frame_origin, into_frame, point_width, shifted,
};
use crate::model::{PolicyNet, STATE_DIM};
use crate::policy::Policy;

/// One training step, for progress bars.
#[derive(Clone, Copy, Debug)]
pub struct Step {
    /// Steps done.
    pub step: usize,
    /// Of how many.
    pub total: usize,
    /// The step's total loss.
    pub loss: f32,
}

/// What training did (`training-report.json` beside the policy).
#[derive(Clone, Debug, Serialize)]
pub struct TrainingReport {
    /// The task.
    pub task: String,
    /// Demonstration episodes and frames trained on.
    pub episodes: usize,
    /// Frames.
    pub frames: usize,
    /// Steps run.
    pub steps: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Mean flow loss of the first and last tenth of the steps.
    pub flow_loss: (f32, f32),
    /// Mean head loss (importance and progress MSE, gripper cross-entropy) of the first and
    /// last tenth of the steps.
    pub head_loss: (f32, f32),
    /// Per 1% of the steps: (step, flow loss, head loss) averaged over it.
    pub curve: Vec<(usize, f32, f32)>,
}

/// The learning rate at `step` of `total`: cosine from `base` to `base / 10`.
fn learning_rate(base: f64, step: usize, total: usize) -> f64 {
    let s = step as f64 / total.max(1) as f64;
    base * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * s).cos()))
}

/// One batch's tensors.
struct Batch {
    points: Tensor<3>,
    state: Tensor<2>,
    chunk: Tensor<2>,
    /// `[B, H]`: the gripper closed (1) or open (0) at each chunk step.
    closed: Tensor<2>,
    importance: Tensor<2>,
    progress: Tensor<2>,
}

fn batch(
    demos: &Demonstrations,
    config: &PolicyConfig,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Batch {
    let (b, p, h, r) = (
        config.batch,
        config.points,
        config.horizon,
        demos.relationships.max(1),
    );
    let width = point_width(demos.entity_classes);
    let mut points = Vec::with_capacity(b * p * width);
    let mut state = Vec::with_capacity(b * STATE_DIM);
    let mut chunk = Vec::with_capacity(b * h * STATE_DIM);
    let mut closed = Vec::with_capacity(b * h);
    let mut importance = Vec::with_capacity(b * r);
    let mut progress = Vec::with_capacity(b);
    for _ in 0..b {
        let picked = &demos.samples[rng.random_range(0..demos.samples.len())];
        let displaced = recovery_sample(picked, demos, config, rng);
        let s = displaced.as_ref().unwrap_or(picked);
        let shift = table_shift(config.translation_augmentation, rng);
        let moved = shifted(s.state, shift);
        let origin = frame_origin(&moved, config.tcp_frame);
        let to_frame = std::array::from_fn(|i| shift[i] - origin[i]);
        draw_points(
            &s.points,
            &s.entities,
            demos.entity_classes,
            p,
            &demos.stats,
            to_frame,
            rng,
            &mut points,
        );
        state.extend(demos.stats.state_input(&moved, config.state_position));
        for step in &s.chunk {
            let step = into_frame(shifted(*step, shift), &moved, config.tcp_frame);
            chunk.extend(demos.stats.action(&step));
            closed.push(if step[STATE_DIM - 1] > 0.5 { 1.0 } else { 0.0 });
        }
        importance.extend(s.importance.iter().copied());
        importance.resize(importance.len().div_ceil(r) * r, 0.0);
        progress.push(s.progress);
    }
    let t2 = |v: Vec<f32>, w: usize| Tensor::<2>::from_data(TensorData::new(v, [b, w]), device);
    Batch {
        points: Tensor::<3>::from_data(TensorData::new(points, [b, p, width]), device),
        state: t2(state, STATE_DIM),
        chunk: t2(chunk, h * STATE_DIM),
        closed: t2(closed, h),
        importance: t2(importance, r),
        progress: t2(progress, 1),
    }
}

/// With `recovery_shift`, for half of the frames in which the gripper is open: the frame with
/// the gripper displaced by a uniform offset in `[-shift, shift]` on each axis (its points and
/// the TCP moved, the rest of the scene where it was) and a chunk that returns to the
/// demonstrated one linearly over `execute` steps. `None`: the frame as demonstrated.
fn recovery_sample(
    s: &Sample,
    demos: &Demonstrations,
    config: &PolicyConfig,
    rng: &mut ChaCha8Rng,
) -> Option<Sample> {
    let half = config.recovery_shift;
    let gripper = demos.gripper_entity?;
    if half <= 0.0 || s.state[STATE_DIM - 1] > 0.5 || rng.random::<f32>() < 0.5 {
        return None;
    }
    let d: [f32; 3] = std::array::from_fn(|_| rng.random_range(-half..=half));
    let mut out = s.clone();
    for (p, &label) in out.points.iter_mut().zip(&s.entities) {
        if label == gripper {
            *p = std::array::from_fn(|i| p[i] + d[i]);
        }
    }
    out.state = shifted(s.state, d);
    let steps = config.execute.max(1) as f32;
    for (k, step) in out.chunk.iter_mut().enumerate() {
        let remaining = (1.0 - (k + 1) as f32 / steps).max(0.0);
        *step = shifted(*step, d.map(|v| v * remaining));
    }
    Some(out)
}

/// A shift in the table plane, uniform in `[-half, half]` on x and y (none at 0).
fn table_shift(half: f32, rng: &mut ChaCha8Rng) -> [f32; 3] {
    if half > 0.0 {
        [
            rng.random_range(-half..=half),
            rng.random_range(-half..=half),
            0.0,
        ]
    } else {
        [0.0; 3]
    }
}

/// Mean binary cross-entropy of `logits` against 0/1 `targets`, in the stable form
/// `max(x, 0) - x y + ln(1 + e^-|x|)`.
fn binary_cross_entropy(logits: Tensor<2>, targets: Tensor<2>) -> Tensor<1> {
    let softplus = (logits.clone().abs().neg().exp() + 1.0).log();
    (logits.clone().clamp_min(0.0) - logits * targets + softplus).mean()
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32")[0]
}

/// Trains a policy for `task` on `demos` on `device` (its autodiff form for training).
pub fn train(
    task: &str,
    demos: &Demonstrations,
    config: &PolicyConfig,
    device: &Device,
    on_step: &mut dyn FnMut(Step),
) -> Result<(Policy, TrainingReport), String> {
    config.validate()?;
    let started = Instant::now();
    let ad = device.clone().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x0090_11c7);
    let mut net = rafail_labelers::seeded_init(&ad, config.seed, || {
        PolicyNet::new(config, demos.relationships, demos.entity_classes, &ad)
    });
    let mut optim = AdamConfig::new()
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    let width = config.horizon * STATE_DIM;
    let mut history: Vec<(f32, f32)> = Vec::with_capacity(config.steps);
    for step in 0..config.steps {
        let x = batch(demos, config, &mut rng, &ad);
        // Every frame's embedding and chunk, repeated for its flow draws.
        let draws = config.batch * config.flow_draws;
        let noise: Vec<f32> = (0..draws * width)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        let times: Vec<f32> = (0..draws).map(|_| rng.random::<f32>()).collect();
        let x0 = Tensor::<2>::from_data(TensorData::new(noise, [draws, width]), &ad);
        let t = Tensor::<2>::from_data(TensorData::new(times, [draws, 1]), &ad);
        let x1 = x.chunk.repeat_dim(0, config.flow_draws);
        let xt = x0.clone() * (t.clone().neg() + 1.0) + x1.clone() * t.clone();
        let embedding = net.embed(x.points, x.state);
        let v = net.velocity(embedding.clone().repeat_dim(0, config.flow_draws), xt, t);
        let flow = (v - (x1 - x0)).square().mean();
        let logits = net.gripper_logits(embedding.clone());
        let (importance, progress) = net.heads(embedding);
        let heads = (importance - x.importance).square().mean()
            + (progress - x.progress).square().mean()
            + binary_cross_entropy(logits, x.closed);
        let total = flow.clone() + heads.clone() * config.head_weight;
        let values = (scalar(flow), scalar(heads));
        if !(values.0.is_finite() && values.1.is_finite()) {
            return Err(format!(
                "policy training diverged at step {} (flow loss {}, head loss {}); lower policy.learning_rate",
                step + 1,
                values.0,
                values.1
            ));
        }
        let grads = GradientsParams::from_grads(total.backward(), &net);
        net = optim.step(
            learning_rate(config.learning_rate, step, config.steps),
            net,
            grads,
        );
        history.push(values);
        on_step(Step {
            step: step + 1,
            total: config.steps,
            loss: values.0 + config.head_weight * values.1,
        });
    }
    let report = report(
        task,
        demos,
        config,
        &history,
        started.elapsed().as_secs_f64(),
    );
    let policy = Policy {
        task: task.to_owned(),
        relationships: demos.relationships,
        entity_classes: demos.entity_classes,
        config: config.clone(),
        stats: demos.stats.clone(),
        net: net.valid(),
        device: device.clone(),
    };
    Ok((policy, report))
}

fn report(
    task: &str,
    demos: &Demonstrations,
    config: &PolicyConfig,
    history: &[(f32, f32)],
    seconds: f64,
) -> TrainingReport {
    let mean = |part: &[(f32, f32)]| {
        let n = part.len().max(1) as f32;
        (
            part.iter().map(|v| v.0).sum::<f32>() / n,
            part.iter().map(|v| v.1).sum::<f32>() / n,
        )
    };
    let tenth = (history.len() / 10).max(1).min(history.len());
    let (first, last) = (
        mean(&history[..tenth]),
        mean(&history[history.len() - tenth..]),
    );
    let bucket = (history.len() / 100).max(1);
    let curve = history
        .chunks(bucket)
        .enumerate()
        .map(|(i, part)| {
            let (f, h) = mean(part);
            (i * bucket + part.len(), f, h)
        })
        .collect();
    TrainingReport {
        task: task.to_owned(),
        episodes: demos.episodes,
        frames: demos.samples.len(),
        steps: config.steps,
        seconds,
        flow_loss: (first.0, last.0),
        head_loss: (first.1, last.1),
        curve,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Stats;

    fn demonstrations(sample: Sample) -> Demonstrations {
        let unit = Stats {
            point_mean: [0.0; 3],
            point_std: [1.0; 3],
            state_mean: [0.0; STATE_DIM],
            state_std: [1.0; STATE_DIM],
            action_mean: [0.0; STATE_DIM],
            action_std: [1.0; STATE_DIM],
        };
        Demonstrations {
            samples: vec![sample],
            relationships: 1,
            entity_classes: 0,
            stats: unit,
            gripper_entity: Some(0),
            episodes: 1,
        }
    }

    /// The displaced frame moves the gripper's points and the TCP together, leaves the rest of
    /// the scene, and steers the chunk back onto the demonstration by the `execute`-th step;
    /// a closed gripper (it may hold the object) is never displaced.
    #[test]
    fn a_recovery_sample_displaces_the_gripper_and_returns_to_the_demonstration() {
        let chunk: Vec<[f32; STATE_DIM]> = (1..=6)
            .map(|k| [0.1 * k as f32, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0, 0.0])
            .collect();
        let sample = Sample {
            points: vec![[0.0, 0.0, 0.3], [0.5, 0.0, 0.05]],
            entities: vec![0, 1],
            state: [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0, 0.0],
            chunk: chunk.clone(),
            importance: vec![0.5],
            progress: 0.1,
        };
        let demos = demonstrations(sample.clone());
        let config = PolicyConfig {
            recovery_shift: 0.03,
            horizon: 6,
            execute: 3,
            ..PolicyConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let displaced = (0..64)
            .find_map(|_| recovery_sample(&sample, &demos, &config, &mut rng))
            .expect("half of the open-gripper frames are displaced");
        let d: [f32; 3] = std::array::from_fn(|i| displaced.state[i] - sample.state[i]);
        assert!(d.iter().all(|v| v.abs() <= 0.03) && d.iter().any(|v| *v != 0.0));
        for (i, di) in d.iter().enumerate() {
            assert!((displaced.points[0][i] - sample.points[0][i] - di).abs() < 1e-6);
        }
        assert_eq!(displaced.points[1], sample.points[1], "the object stays");
        for (k, (moved, demo)) in displaced.chunk.iter().zip(&chunk).enumerate() {
            let left = (1.0 - (k + 1) as f32 / 3.0).max(0.0);
            for (i, di) in d.iter().enumerate() {
                assert!((moved[i] - demo[i] - di * left).abs() < 1e-6, "step {k}");
            }
        }
        let mut closed = sample;
        closed.state[STATE_DIM - 1] = 1.0;
        assert!((0..64).all(|_| recovery_sample(&closed, &demos, &config, &mut rng).is_none()));
        let off = PolicyConfig {
            recovery_shift: 0.0,
            ..PolicyConfig::default()
        };
        assert!(
            (0..64).all(|_| recovery_sample(&demos.samples[0], &demos, &off, &mut rng).is_none())
        );
    }

    #[test]
    fn binary_cross_entropy_matches_its_definition_and_stays_finite() {
        let device = Device::flex();
        let t = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [1, 4]), &device);
        // Logit 0: ln 2 whatever the target; large logits of the right sign: about 0, of the
        // wrong sign: about |x|, never inf.
        let at = |x: Vec<f32>, y: Vec<f32>| scalar(binary_cross_entropy(t(x), t(y)));
        assert!((at(vec![0.0; 4], vec![0.0, 1.0, 0.0, 1.0]) - std::f32::consts::LN_2).abs() < 1e-6);
        assert!(at(vec![100.0, -100.0, 100.0, -100.0], vec![1.0, 0.0, 1.0, 0.0]) < 1e-6);
        let wrong = at(vec![100.0, -100.0, 100.0, -100.0], vec![0.0, 1.0, 0.0, 1.0]);
        assert!((wrong - 100.0).abs() < 1e-3, "{wrong}");
    }
}
